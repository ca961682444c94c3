# One CPU process, fp32 (the same as `python jobs/train_*.py ...`).
#   accelerate launch --config_file jobs/configs/accelerate/cpu.yaml jobs/train_synthetic.py ...
compute_environment: LOCAL_MACHINE
distributed_type: 'NO'
num_machines: 1
num_processes: 1
machine_rank: 0
mixed_precision: 'no'
use_cpu: true
debug: false
