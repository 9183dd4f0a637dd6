# One node, 8 GPUs, data parallel (DDP): every GPU holds the whole model with its fp32 gradients and AdamW
# state, 16 bytes per parameter before activations. That fits the small preset (0.61 B parameters: 9.8 GB)
# but not the paper preset (8.2 B: 131 GB on every GPU): train that one with fsdp_8gpu.yaml.
# presets: small, cpu, tiny
#   accelerate launch --config_file configs/accelerate/ddp_8gpu.yaml $(which lerobot-train) \
#     --config_path=configs/libero_spatial.json --policy.preset=small --batch_size=2
# --batch_size is per GPU: 8 x 2 windows of 16 frames = the paper's 256 frames per step.
compute_environment: LOCAL_MACHINE
distributed_type: MULTI_GPU
num_machines: 1
machine_rank: 0
num_processes: 8           # one process per GPU
gpu_ids: all
rdzv_backend: static
same_network: true
mixed_precision: "no"      # lerobot-train sets bf16 autocast from --policy.dtype (the presets' bfloat16)
use_cpu: false
