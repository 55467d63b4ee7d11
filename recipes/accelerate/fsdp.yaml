# accelerate launch --config_file recipes/accelerate/fsdp.yaml --num_processes 8 -m workbench.cli train recipes/fast_llm_qwen15_1p8b_lora.yaml model.path=DIR data.dataset=DIR train.gradient_checkpointing=false
# FSDP (full sharding, one Qwen2 decoder layer per unit). FSDP does its own activation checkpointing
# (fsdp_activation_checkpointing), so turn the recipe's off.
compute_environment: LOCAL_MACHINE
distributed_type: FSDP
fsdp_config:
  fsdp_version: 2
  fsdp_auto_wrap_policy: TRANSFORMER_BASED_WRAP
  fsdp_transformer_layer_cls_to_wrap: Qwen2DecoderLayer
  fsdp_reshard_after_forward: true
  fsdp_state_dict_type: FULL_STATE_DICT
  fsdp_cpu_ram_efficient_loading: true
  fsdp_activation_checkpointing: true
  fsdp_offload_params: false
num_machines: 1
num_processes: 8
mixed_precision: bf16
machine_rank: 0
main_training_function: main
rdzv_backend: static
same_network: true
use_cpu: false
