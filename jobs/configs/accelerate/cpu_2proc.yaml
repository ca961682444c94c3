# Two CPU processes with gloo and synchronised gradients (TOOLCHAIN.md: the
# working recipe is MULTI_GPU + use_cpu + a fixed port; `--cpu --num_processes 2`
# silently starts one process).  Used by tests/test_distributed.py, which
# overrides the port with --main_process_port to avoid collisions.
compute_environment: LOCAL_MACHINE
distributed_type: MULTI_GPU
num_machines: 1
num_processes: 2
machine_rank: 0
main_process_ip: 127.0.0.1
main_process_port: 29531
rdzv_backend: static
same_network: true
mixed_precision: 'no'
use_cpu: true
debug: false
