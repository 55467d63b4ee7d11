# accelerate launch --config_file recipes/accelerate/ddp.yaml --num_processes 8 -m workbench.cli train recipes/fast_llm_qwen15_1p8b_lora.yaml model.path=DIR data.dataset=DIR
# Multi-GPU data parallel on one machine (num_processes = GPUs); the recipe keeps its global batch by
# deriving the gradient accumulation from optim.global_batch_size.
compute_environment: LOCAL_MACHINE
distributed_type: MULTI_GPU
num_machines: 1
num_processes: 8
gpu_ids: all
mixed_precision: bf16
machine_rank: 0
main_training_function: main
rdzv_backend: static
same_network: true
use_cpu: false
