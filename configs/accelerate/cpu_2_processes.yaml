# Two training processes on one machine's CPUs (gloo), for testing the multi-process path without GPUs:
#   accelerate launch --config_file configs/accelerate/cpu_2_processes.yaml $(which lerobot-train) \
#     --policy.type=memoryvla --policy.device=cpu ...
# distributed_type MULTI_GPU only selects Accelerate's torchrun launcher (its CPU setting, use_cpu: true,
# starts a single process unless MPI is installed); lerobot-train then runs every process on the CPU
# with the gloo backend because --policy.device=cpu.
compute_environment: LOCAL_MACHINE
distributed_type: MULTI_GPU
num_machines: 1
machine_rank: 0
num_processes: 2
main_process_port: 29533
rdzv_backend: static
same_network: true
mixed_precision: "no"      # lerobot-train sets the precision from --policy.dtype
use_cpu: false
