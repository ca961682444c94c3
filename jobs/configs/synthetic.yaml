# The embedded synthetic world at a small resolution, for CPU runs and the demo.
# The model is shrunk (tiny SAM stand-in, small STST grid) so a CPU trains it in
# minutes, and so is the schedule: the paper's lr 1e-4 with 5 warm-up epochs of 100
# spends the first ~600 steps of a 128-pair world warming up, more than a CPU run
# has.  lr 5e-4 (measured: val AbsRel 0.96 -> 0.61 after 64 steps; unchanged at 1e-4
# after 32), a quarter-epoch warm-up, 10 epochs.  README: Decisions.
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
  lr: 5.0e-4
schedule:
  warmup_epochs: 0.25
  # ...and never under 32 steps: with the direct alignment's motion in the warp from step 1, a
  # 16-pair world's quarter epoch (4 steps) let the photometric terms drive the untrained depth to
  # its lower bound for good (docs/decisions.md).  The learning benchmark's 1,024 pairs: 32 anyway.
  warmup_min_steps: 32
train:
  epochs: 10
  log_every: 10
eval:
  every_steps: 200
  num_vis: 2
checkpoint:
  every_steps: 200
  keep_last: 2
