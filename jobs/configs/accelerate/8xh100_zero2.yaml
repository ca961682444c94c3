# One node, 8 GPUs, DeepSpeed ZeRO-2, bf16.  Launch from the repository root
# (the DeepSpeed JSON path is relative to it):
#   accelerate launch --config_file jobs/configs/accelerate/8xh100_zero2.yaml jobs/train_nuscenes.py --shards shards/nuscenes
compute_environment: LOCAL_MACHINE
distributed_type: DEEPSPEED
deepspeed_config:
  deepspeed_config_file: jobs/configs/deepspeed/zero2_bf16.json
  zero3_init_flag: false
num_machines: 1
num_processes: 8
machine_rank: 0
main_process_port: 29500
rdzv_backend: static
same_network: true
use_cpu: false
debug: false
