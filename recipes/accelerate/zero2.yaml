# accelerate launch --config_file recipes/accelerate/zero2.yaml --num_processes 8 -m workbench.cli train recipes/fast_llm_qwen25_1p5b_lora.yaml model.path=DIR data.dataset=DIR
# DeepSpeed ZeRO stage 2 (optimizer states + gradients sharded); needs `pip install deepspeed`.
# "auto" batch values are taken from the recipe (per-device batch, derived accumulation).
compute_environment: LOCAL_MACHINE
distributed_type: DEEPSPEED
deepspeed_config:
  zero_stage: 2
  offload_optimizer_device: none
  offload_param_device: none
  gradient_accumulation_steps: auto
  gradient_clipping: auto
  zero3_init_flag: false
num_machines: 1
num_processes: 8
mixed_precision: bf16
machine_rank: 0
main_training_function: main
rdzv_backend: static
same_network: true
use_cpu: false
