# workbench train recipes/scene_encoder_cpu_memory.yaml data.dataset=data/contrastive run.output_dir=runs/enc_memory
# The temporal recipe (scene_encoder_cpu_temporal.yaml: model.frames=2, the epoch picked on 15 % of the training
# episodes held out of training) with a third head, g_dec (model.decision_dim), trained on the set's decision column
# (the memory bank's S, moco.lambda_dec: same decision = positives); the token is g_act ⊕ g_acc ⊕ g_dec (384 values)
# and the memory retrieves by all of it. The backbone trains (model.freeze_backbone=false; about 6 min with run.threads=1),
# records that repeat their episode's previous one are left out of training (data.drop_near_duplicates), and the
# epoch kept is the best on the hold-out by data.select_by=memory (ACT balanced P@1, ACC P@1, decision agreement).
# Data: workbench build contrastive --source native --input runs/collect --out data/contrastive
# Result: held-out exemplar decision agreement (top 3, whole token) 0.571, ACC P@1 0.821, ACT balanced P@1 0.451,
# ACT P@1 0.805 (mean of 3 seeds; text 0.516, ego_prev 0.538 / 0.813 / 0.439 / 0.843) on 160 simulator episodes.
recipe: scene_encoder
run:
  output_dir: runs/scene_encoder_cpu_memory
  seed: 0
  log_every_steps: 10
  device: cpu
data:
  dataset: ""
  weighted_sampling: true
  val_max_queries: 600
  val_max_bank: 1500
  holdout_episodes: 0.15
  select_by: memory
  drop_near_duplicates: true
  near_duplicate_ego: 0.05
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
  freeze_backbone: false
  frames: 2
  delta_scale_mps: 1.0
  decision_dim: 128
  decision_input: fused
moco:
  queue_size: 2048
  momentum: 0.99
  temperature: 0.07
  sigma_act: 0.08
  loss: paper
  lambda_act: 1.0
  lambda_acc: 1.0
  lambda_dec: 1.0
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
