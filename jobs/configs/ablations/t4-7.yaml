# The paper's ablation study, Table IV row 7: full (L_d + L_curvature).
# Launch on top of a dataset recipe: python jobs/train_ddad.py --ablation t4-7 ...  (jobs/configs/ablations/README.md)
table: IV
row: 7
label: full (L_d + L_curvature)
set: {}
