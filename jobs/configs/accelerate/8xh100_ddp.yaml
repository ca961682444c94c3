# One node, 8 GPUs, DDP (NCCL), bf16 autocast.
#   accelerate launch --config_file jobs/configs/accelerate/8xh100_ddp.yaml jobs/train_nuscenes.py --shards shards/nuscenes
compute_environment: LOCAL_MACHINE
distributed_type: MULTI_GPU
num_machines: 1
num_processes: 8
machine_rank: 0
gpu_ids: all
main_process_port: 29500
rdzv_backend: static
same_network: true
mixed_precision: bf16
use_cpu: false
debug: false
