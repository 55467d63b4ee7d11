# workbench train recipes/vlm_internvl_8b_lora.yaml model.path=models/InternVL3-8B-hf data.dataset=data/instruct_internvl
# Multi-GPU: accelerate launch --config_file recipes/accelerate/ddp.yaml -m workbench.cli train recipes/vlm_internvl_8b_lora.yaml ...
# (zero2.yaml / zero3.yaml / fsdp.yaml likewise; multi-node: sbatch recipes/slurm/train_multinode.sbatch recipes/vlm_internvl_8b_lora.yaml ...)
# Trains the slow system's VLM: LoRA SFT of native InternVL (the transformers `-hf` checkpoints, no remote code) at
# 448 px, one 448-px tile per image (model.crop_to_patches=false). The paper's InternVL settings: AdamW beta 0.9/0.99,
# cosine from lr 4e-5, global batch 8, 5 epochs, bf16, gradient checkpointing; vision tower frozen and outside the
# LoRA targets, projector frozen unless model.train_projector=true.
# Data: workbench build instruct --spec datasets/nuscenes-scene0061.yaml --out data/instruct_internvl box_format=internvl
# Result: not measured yet; measured figures go to docs/results.md.
recipe: vlm
run:
  output_dir: runs/vlm_internvl_8b_lora
  seed: 0
  log_every_steps: 10
  checkpoint_every_steps: 200
  keep_checkpoints: 2
  device: auto
model:
  family: internvl
  path: ""
  dtype: bfloat16
  attn_implementation: sdpa
  crop_to_patches: false
  max_patches: 12
  freeze_vision: true
  train_projector: false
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
  eval_max_examples: 128
  max_length: 4096
optim:
  lr: 4.0e-5
  adam_beta1: 0.9
  adam_beta2: 0.99
  weight_decay: 0.0
  schedule: cosine
  warmup_steps: 0.03
  global_batch_size: 8
  per_device_batch_size: 1
  epochs: 5
  max_grad_norm: 1.0
train:
  bf16: true
  gradient_checkpointing: true
  dataloader_workers: 4
