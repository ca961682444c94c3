# DDAD, the paper's recipe: as nuScenes but D_max 200 m.  CAMERA_01 has about
# twice the focal length of the others; model.focal_ref (fx / W of the
# reference cameras) turns on the model's focal-length depth scaling, so one
# network predicts metric depth for both kinds of camera.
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
  # Local weight files (nothing downloads at run time); see README "Weights".
  sam_checkpoint: weights/mobile_sam.pt
  resnet_weights: weights/resnet34-b627a593.pth
  # fx / W of DDAD's five ordinary cameras (1057-1063 px over 1936 px in the calibration of
  # ../shared/data/real/ddad_dgp scene_02; crop and resize keep the ratio). CAMERA_01 (fx/W 1.127)
  # then predicts 2.06x the reference depth, as SurroundDepth scales by focal length.
  focal_ref: 0.547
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
  # Table I evaluates DDAD at 200 m, Tables III and IV (the ablations) at 80 m: both in one pass,
  # logged under val/ and val_80m/
  max_depths: [200, 80]
checkpoint:
  every_steps: 2000
  keep_last: 3
