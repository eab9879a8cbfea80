# accelerate config for the paper's full fine-tune of DS-VLA on Qwen2.5-VL-3B: one node, 8 GPUs,
# FSDP full sharding of weights, gradients and AdamW state, one Qwen2.5-VL decoder layer or
# vision block per FSDP unit, bf16 compute over fp32 master weights (the policy's dtype=bfloat16
# makes lerobot-train ask accelerate for the same mixed precision).
#   accelerate launch --config_file configs/accelerate/fsdp_qwen2_5_vl_3b.yaml $(which lerobot-train) \
#     --config_path=configs/policy/dsvla_paper.json --dataset.repo_id=HuggingFaceVLA/libero ...
# The policy's other modules (queries, FiLM, GRU, spiking head: about 40 M parameters) form the
# root unit. use_orig_params keeps LeRobot's two parameter groups (VLM lr 1e-5, the rest 1e-4) and
# frozen parts (freeze_vision_tower) inside one unit working. FULL_STATE_DICT is what
# lerobot-train's checkpointing gathers (FSDP version 1 API).
compute_environment: LOCAL_MACHINE
distributed_type: FSDP
downcast_bf16: "no"
fsdp_config:
  fsdp_version: 1
  fsdp_auto_wrap_policy: TRANSFORMER_BASED_WRAP
  fsdp_transformer_layer_cls_to_wrap: Qwen2_5_VLDecoderLayer,Qwen2_5_VLVisionBlock
  fsdp_sharding_strategy: FULL_SHARD
  fsdp_backward_prefetch: BACKWARD_PRE
  fsdp_forward_prefetch: false
  fsdp_offload_params: false
  fsdp_cpu_ram_efficient_loading: false
  fsdp_sync_module_states: true
  fsdp_use_orig_params: true
  fsdp_state_dict_type: FULL_STATE_DICT
machine_rank: 0
main_training_function: main
mixed_precision: bf16
num_machines: 1
num_processes: 8
rdzv_backend: static
same_network: true
use_cpu: false
