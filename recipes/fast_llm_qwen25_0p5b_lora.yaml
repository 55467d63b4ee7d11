# workbench train recipes/fast_llm_qwen25_0p5b_lora.yaml model.path=models/Qwen2.5-0.5B-Instruct data.dataset=data/memory/sft
# Multi-GPU: accelerate launch --config_file recipes/accelerate/ddp.yaml -m workbench.cli train recipes/fast_llm_qwen25_0p5b_lora.yaml ...
# Trains the fast system's LLM with the paper's settings on Qwen2.5-0.5B-Instruct (fits a small GPU; model.path, a
# local download): LoRA SFT, loss on the answer only, AdamW beta 0.9/0.95, cosine from lr 1e-5, global batch 8 (the
# accumulation is derived from the GPU count), 5 epochs, bf16, gradient checkpointing.
# Data (the builder's few-shot defaults: k = 3 memories from other training episodes, one per episode, 30 % of the
# prompts without memories; override: LeapAD's prompt layout):
#   workbench build memory --source native --input runs/collect --out data/memory --fewshot --reflection fewshot.layout=paper
# Result: not measured yet; measured figures go to docs/results.md.
recipe: fast_llm
run:
  output_dir: runs/fast_llm_qwen25_0p5b_lora
  seed: 0
  log_every_steps: 10
  checkpoint_every_steps: 200
  keep_checkpoints: 2
  device: auto
model:
  path: ""
  from_scratch: false
  trust_remote_code: false
  dtype: bfloat16
  attn_implementation: sdpa
lora:
  enabled: true
  r: 16
  alpha: 32
  dropout: 0.05
  target_modules: [q_proj, k_proj, v_proj, o_proj, gate_proj, up_proj, down_proj]
data:
  dataset: ""
  train_split: train
  eval_split: val
  eval_max_examples: 256
  max_length: 2048
optim:
  lr: 1.0e-5
  adam_beta1: 0.9
  adam_beta2: 0.95
  weight_decay: 0.0
  schedule: cosine
  warmup_steps: 0.03
  global_batch_size: 8
  per_device_batch_size: 2
  epochs: 5
  max_grad_norm: 1.0
train:
  bf16: true
  gradient_checkpointing: true
  dataloader_workers: 2
