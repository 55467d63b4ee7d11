# workbench train recipes/scene_encoder_cpu.yaml data.dataset=data/contrastive run.output_dir=runs/scene_encoder_cpu
# Scene encoder (dual-space MoCo) for a 2-core CPU on a few thousand frames: a 4-layer, width-128 ViT at
# 112 px, AdamW (SGD 0.03 is the GPU/paper setting and is slow to start on CPU-sized runs), batch 64, a
# 2048-key queue. Variants: model.pooling=attention|flatten, model.use_ego=false, moco.loss=supcon,
# model.frames=2 (recipes/scene_encoder_cpu_temporal.yaml: needs the previous frame at inference).
#
# freeze_backbone: the randomly initialised ViT stays fixed and only the projection, ego MLP and heads train on
# its cached patch features. On 120 simulator episodes (2,735 train / 1,335 held-out frames) that beat
# training the whole ViT on held-out episodes (ACT balanced P@1 0.296 vs 0.252, ACC P@1 0.640 vs 0.607; the
# whole ViT over-fits 83 training episodes) and trains in ~3 min instead of ~7-10 on one thread.
# model.freeze_backbone=false trains everything (with model.pretrained=WEIGHTS it fine-tunes them).
# moco.sigma_act 0.08 is the training positives' |Δsteer| (the eval keeps 0.04): 0.302 / 0.654 vs 0.296 / 0.640.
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
