# The paper's ablation study, Table IV row 6: no L_curvature.
# Launch on top of a dataset recipe: python jobs/train_ddad.py --ablation t4-6 ...  (jobs/configs/ablations/README.md)
table: IV
row: 6
label: no L_curvature
set:
  loss: {use_curvature: false}
