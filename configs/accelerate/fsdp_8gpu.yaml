# One node, 8 GPUs, FSDP full shard: the paper's setting for the 8B model (parameters, gradients and AdamW
# state sharded over the 8 GPUs; bf16 compute on fp32 master weights; activation checkpointing through
# --policy.gradient_checkpointing=true and --policy.vision_gradient_checkpointing=true).
#   accelerate launch --config_file configs/accelerate/fsdp_8gpu.yaml $(which lerobot-train) \
#     --config_path=configs/libero_spatial.json --batch_size=2
compute_environment: LOCAL_MACHINE
distributed_type: FSDP
num_machines: 1
machine_rank: 0
num_processes: 8
rdzv_backend: static
same_network: true
mixed_precision: "no"      # lerobot-train sets bf16 from --policy.dtype; parameters stay fp32
use_cpu: false
fsdp_config:
  fsdp_version: 1
  fsdp_sharding_strategy: FULL_SHARD
  fsdp_auto_wrap_policy: TRANSFORMER_BASED_WRAP
  # The repeated blocks (lerobot_policy_memoryvla.distributed.fsdp_unit_classes): the ViT blocks of DINOv2 and
  # SigLIP (timm's Block), DiT blocks, LLaMA decoder layers and the PCMB (present, without parameters, also
  # with --policy.memory_type=none). Everything else
  # (token embedding, projector, SE bottleneck, DiT embedders) is in the root unit.
  fsdp_transformer_layer_cls_to_wrap: Block,DiTBlock,LlamaDecoderLayer,PerceptualCognitiveMemory
  # Required with frozen parts (--policy.freeze_llm / freeze_vision_backbones): a flat parameter may then
  # mix trainable and frozen tensors, and the optimizer sees the original parameters.
  fsdp_use_orig_params: true
  # Only rank 0 reads the weights (a converted checkpoint or the hub); the other ranks build placeholders
  # that cost no host RAM and receive rank 0's values here.
  fsdp_cpu_ram_efficient_loading: true
  fsdp_sync_module_states: true
  fsdp_offload_params: false
  fsdp_backward_prefetch: BACKWARD_PRE
  fsdp_forward_prefetch: false
  # lerobot-train saves a full state dict on rank 0, which is what the policy's from_pretrained reads.
  fsdp_state_dict_type: FULL_STATE_DICT
  fsdp_activation_checkpointing: false   # the policy's own switches checkpoint the LLM and the ViTs
