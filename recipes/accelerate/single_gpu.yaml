# accelerate launch --config_file recipes/accelerate/single_gpu.yaml -m workbench.cli train recipes/fast_llm_qwen15_1p8b_lora.yaml model.path=DIR data.dataset=DIR
compute_environment: LOCAL_MACHINE
distributed_type: 'NO'
num_machines: 1
num_processes: 1
gpu_ids: '0'
mixed_precision: bf16
machine_rank: 0
main_training_function: main
rdzv_backend: static
same_network: true
use_cpu: false
