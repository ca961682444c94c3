# The paper's ablation study, Table III row 2: + ST.
# Launch on top of a dataset recipe: python jobs/train_ddad.py --ablation t3-2 ...  (jobs/configs/ablations/README.md)
table: III
row: 2
label: + ST
set:
  model: {use_stst: true, use_sam: false, use_depth_in_pose: false}
  loss: {use_semantic: false}
