# One GPU, bf16 autocast.
compute_environment: LOCAL_MACHINE
distributed_type: 'NO'
num_machines: 1
num_processes: 1
machine_rank: 0
gpu_ids: '0'
mixed_precision: bf16
use_cpu: false
debug: false
