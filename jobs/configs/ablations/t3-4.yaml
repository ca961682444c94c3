# The paper's ablation study, Table III row 4: full (ST + SAM + DM).
# Launch on top of a dataset recipe: python jobs/train_ddad.py --ablation t3-4 ...  (jobs/configs/ablations/README.md)
table: III
row: 4
label: full (ST + SAM + DM)
set: {}
