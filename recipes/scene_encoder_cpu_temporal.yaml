# workbench train recipes/scene_encoder_cpu_temporal.yaml data.dataset=data/contrastive run.output_dir=runs/enc2f
# Trains the scene encoder with two frames (model.frames=2): the episode's previous record is stacked as 3 more image
# channels and the change of vx, vy, speed since it is appended to the ego vector, so inference needs the previous
# frame (train.data.temporal_inputs). The encoder kept is the epoch best on 15 % of the training episodes held out of
# training (data.holdout_episodes, data.select_by=mean), never on the evaluation's queries.
# Data: workbench build contrastive --source native --input runs/collect --out data/contrastive
# Result: held-out ACC P@1 0.818 (mean of 3 seeds; best baseline 0.808) on 160 simulator episodes; docs/results.md.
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
