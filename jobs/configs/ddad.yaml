# DDAD, the paper's recipe: as nuScenes but D_max 200 m.  CAMERA_01 has about
# twice the focal length of the others; model.focal_ref (fx / W of the
# reference cameras) turns on the model's focal-length depth scaling (off here,
# as in the paper, which does not mention it).
job: ddad
data:
  dataset: ddad
  shards: shards/ddad
  train_split: train
  val_split: val
  batch_size: 1
  num_workers: 4
  augment: true
model:
  min_depth: 0.1
  max_depth: 200.0
  sam_encoder: mobilesam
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
