# Several nodes of 8 GPUs each, FSDP full shard (as fsdp_8gpu.yaml). Run the same command on every node,
# changing only --machine_rank (0 on the node whose address is main_process_ip):
#   accelerate launch --config_file configs/accelerate/fsdp_multi_node.yaml \
#     --machine_rank=$NODE_RANK --main_process_ip=$MASTER_ADDR $(which lerobot-train) \
#     --config_path=configs/libero_10_90.json --batch_size=2
# The dataset must be readable on every node (a shared filesystem, or the hub cache on each node).
compute_environment: LOCAL_MACHINE
distributed_type: FSDP
num_machines: 2
num_processes: 16          # all processes of all nodes: num_machines x GPUs per node
machine_rank: 0            # overridden by --machine_rank on each node
main_process_ip: 10.0.0.1  # the rank-0 node, reachable from the others
main_process_port: 29500
rdzv_backend: c10d         # torchrun's rendezvous; "static" also works with fixed ranks
same_network: true
mixed_precision: "no"
use_cpu: false
fsdp_config:
  fsdp_version: 1
  fsdp_sharding_strategy: FULL_SHARD
  fsdp_auto_wrap_policy: TRANSFORMER_BASED_WRAP
  fsdp_transformer_layer_cls_to_wrap: Block,DiTBlock,LlamaDecoderLayer,PerceptualCognitiveMemory
  fsdp_use_orig_params: true
  fsdp_cpu_ram_efficient_loading: true
  fsdp_sync_module_states: true
  fsdp_offload_params: false
  fsdp_backward_prefetch: BACKWARD_PRE
  fsdp_state_dict_type: FULL_STATE_DICT
  fsdp_activation_checkpointing: false
