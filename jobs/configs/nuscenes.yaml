# nuScenes, the paper's recipe (Semi-SMD §IV): Adam, lr 1e-4, 100 epochs, 5
# warm-up epochs then per-step cosine decay, D_max 80 m.  The paper does not
# state its batch size: one sample (12 images) per GPU here (README: decisions).
# Shards: python jobs/build_shards.py nuscenes ... --out shards/nuscenes/<split>
job: nuscenes
data:
  dataset: nuscenes
  shards: shards/nuscenes
  train_split: train
  val_split: val
  batch_size: 1
  num_workers: 4
  augment: true
model:
  min_depth: 0.1
  max_depth: 80.0
  sam_encoder: mobilesam
  # Local weight files (nothing downloads at run time); see README "Weights".
  sam_checkpoint: weights/mobile_sam.pt
  resnet_weights: weights/resnet34-b627a593.pth
optim:
  name: adam
  lr: 1.0e-4
schedule:
  warmup_epochs: 5
train:
  epochs: 100
  mixed_precision: auto
eval:
  every_steps: 5000
checkpoint:
  every_steps: 2000
  keep_last: 3
