# accelerate launch --config_file recipes/accelerate/zero3.yaml --num_processes 8 -m workbench.cli train recipes/fast_llm_qwen15_1p8b_lora.yaml model.path=DIR data.dataset=DIR
# DeepSpeed ZeRO stage 3 (parameters sharded too; 16-bit weights gathered on save so RUN/model is usable);
# needs `pip install deepspeed`.
compute_environment: LOCAL_MACHINE
distributed_type: DEEPSPEED
deepspeed_config:
  zero_stage: 3
  offload_optimizer_device: none
  offload_param_device: none
  gradient_accumulation_steps: auto
  gradient_clipping: auto
  zero3_init_flag: true
  zero3_save_16bit_model: true
num_machines: 1
num_processes: 8
mixed_precision: bf16
machine_rank: 0
main_training_function: main
rdzv_backend: static
same_network: true
use_cpu: false
