# The paper's ablation study, Table III row 1: no ST, no SAM, no DM.
# Launch on top of a dataset recipe: python jobs/train_ddad.py --ablation t3-1 ...  (jobs/configs/ablations/README.md)
table: III
row: 1
label: no ST, no SAM, no DM
set:
  model: {use_stst: false, use_sam: false, use_depth_in_pose: false}
  loss: {use_semantic: false}
