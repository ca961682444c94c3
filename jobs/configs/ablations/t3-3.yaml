# The paper's ablation study, Table III row 3: + ST + SAM.
# Launch on top of a dataset recipe: python jobs/train_ddad.py --ablation t3-3 ...  (jobs/configs/ablations/README.md)
table: III
row: 3
label: + ST + SAM
set:
  model: {use_stst: true, use_sam: true, use_depth_in_pose: false}
