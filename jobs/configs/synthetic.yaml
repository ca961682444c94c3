# The embedded synthetic world at a small resolution, for CPU runs and the demo.
# The optimiser recipe is the paper's; the model is shrunk (tiny SAM stand-in,
# small STST grid) so a CPU trains it in minutes.
job: synthetic
data:
  dataset: synthetic
  shards: shards/synthetic
  batch_size: 1
  num_workers: 1
  val_num_workers: 1
  augment: false
  pin_memory: false
model:
  min_depth: 0.1
  max_depth: 80.0
  sam_encoder: tiny
  stst_channels: 32
  stst_height: 4
  stst_width: 6
  stst_heads: 2
  pose_channels: 16
optim:
  name: adam
  lr: 1.0e-4
schedule:
  warmup_epochs: 5
train:
  epochs: 100
  log_every: 10
eval:
  every_steps: 200
  num_vis: 2
checkpoint:
  every_steps: 200
  keep_last: 2
