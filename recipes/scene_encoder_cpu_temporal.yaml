# workbench train recipes/scene_encoder_cpu_temporal.yaml data.dataset=data/contrastive run.output_dir=runs/enc2f
# The CPU recipe with model.frames=2: the previous record of the episode (0.5 s earlier at the simulator's 2 Hz)
# is stacked as 3 more image channels and the change of vx, vy, speed since it is appended to the ego vector.
# Braking follows the speed change and the closing speed, which one frame does not show: on 120 simulator
# episodes (2,735 train / 1,335 held-out frames) held-out ACC P@1 0.782 vs 0.640 for the 1-frame recipe (ego
# state alone 0.616, ego + previous velocities 0.777). Inference needs the previous frame and ego state
# (train.data.temporal_inputs; an episode's first frame uses itself as its previous one).
# Training positives at |Δsteer| < 0.08 (the eval keeps 0.04): ACT balanced P@1 0.285 vs 0.278 at 0.04.
# The encoder kept is the epoch best on 15 % of the training episodes held out of training (data.holdout_episodes,
# data.select_by=mean of ACT balanced and ACC P@1), never on the eval's queries: on 160 mix episodes (seed 41),
# seeds 0 / 1 / 2, held-out ACC P@1 0.821 / 0.808 / 0.825 and ACT balanced 0.328 / 0.340 / 0.318, against
# 0.800 / 0.814 / 0.807 and 0.319 / 0.319 / 0.289 for the last of 8 epochs on all training episodes.
recipe: scene_encoder
run:
  output_dir: runs/scene_encoder_cpu_temporal
  seed: 0
  log_every_steps: 10
  device: cpu
data:
  dataset: ""
  weighted_sampling: true
  val_max_queries: 600
  val_max_bank: 1500
  holdout_episodes: 0.15
  select_by: mean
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
  frames: 2
  delta_scale_mps: 1.0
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
