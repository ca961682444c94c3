# Two nodes of 8 GPUs, DDP.  Run the same command on both nodes, with
# machine_rank 0 on the node whose address is main_process_ip, 1 on the other
# (override per node: --machine_rank 1 --main_process_ip <node0 address>).
# The run folder (checkpoints) must be on a filesystem both nodes share.
compute_environment: LOCAL_MACHINE
distributed_type: MULTI_GPU
num_machines: 2
num_processes: 16
machine_rank: 0
main_process_ip: 10.0.0.1
main_process_port: 29500
rdzv_backend: static
same_network: true
mixed_precision: bf16
use_cpu: false
debug: false
