# workbench train recipes/scene_encoder_cpu.yaml data.dataset=data/contrastive run.output_dir=runs/scene_encoder_cpu
# Trains the scene encoder (MoCo in the ACT and ACC spaces) on a 2-core CPU: a 4-layer, width-128 ViT at 112 px whose
# randomly initialised backbone stays frozen (only pooling, ego MLP and heads train on its cached patch features),
# AdamW, batch 64, a 2048-key queue. model.freeze_backbone=false trains everything (with model.pretrained=WEIGHTS
# it fine-tunes them); ablations: model.pooling=attention|flatten, model.use_ego=false, moco.loss=supcon.
# Data: workbench build contrastive --source native --input runs/collect --out data/contrastive
# Result: held-out ACT P@1 0.834, ACC P@1 0.654 on 120 simulator episodes (ego-state baseline 0.774 / 0.616); docs/results.md.
recipe: scene_encoder
run:
  output_dir: runs/scene_encoder_cpu
  seed: 0
  log_every_steps: 10
  device: cpu
data:
  dataset: ""
  weighted_sampling: true
  val_max_queries: 300
  val_max_bank: 1500
model:
  backbone: vit_small
  image_size_px: 112
  patch_size_px: 16
  vit_layers: 4
  vit_width: 128
  vit_heads: 4
  vit_mlp_dim: 512
  pooling: max
  use_ego: true
  freeze_backbone: true
  frames: 1
moco:
  queue_size: 2048
  momentum: 0.99
  temperature: 0.07
  sigma_act: 0.08
  loss: paper
augment:
  crop_margin: 0.1
  brightness: 0.3
  contrast: 0.3
  saturation: 0.3
  flip_prob: 0.5
optim:
  optimizer: adamw
  lr: 0.001
  weight_decay: 0.05
  batch_size: 64
  epochs: 8
  schedule: cosine
  warmup_steps: 20
