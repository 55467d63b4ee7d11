# torchrun --nproc_per_node 8 -m workbench.cli train recipes/scene_encoder_vitb16.yaml data.dataset=data/contrastive
# (one GPU: workbench train recipes/scene_encoder_vitb16.yaml data.dataset=data/contrastive)
# Trains the scene encoder with the paper's setting: vit_b_16 at 224 px, SGD lr 0.03, momentum 0.9, wd 1e-4, batch
# 128 per process, 12 epochs, cosine, tau 0.07, a 4096-key queue, momentum 0.999. Pretrained backbone weights from a
# local file: model.pretrained=PATH (safetensors or a torchvision state dict); model.freeze_backbone=true trains only
# pooling, ego MLP and heads.
# Data: workbench build contrastive --spec datasets/nuscenes-scene0061.yaml --out data/contrastive
# Result: not measured yet; measured figures go to docs/results.md.
recipe: scene_encoder
run:
  output_dir: runs/scene_encoder_vitb16
  seed: 0
  log_every_steps: 20
  device: auto
data:
  dataset: ""
model:
  backbone: vit_b_16
  image_size_px: 224
  patch_size_px: 16
  pooling: max
  use_ego: true
moco:
  queue_size: 4096
  momentum: 0.999
  temperature: 0.07
  sigma_act: null  # the contrastive set's own (its manifest), the paper's 0.04 by default
  loss: paper
optim:
  optimizer: sgd
  lr: 0.03
  momentum: 0.9
  weight_decay: 0.0001
  batch_size: 128
  epochs: 12
  schedule: cosine
