# The paper's ablation study, Table IV row 5: no L_d (the balance anchor is then 1: not the paper's row 5, see README).
# Launch on top of a dataset recipe: python jobs/train_ddad.py --ablation t4-5 ...  (jobs/configs/ablations/README.md)
table: IV
row: 5
label: 'no L_d (the balance anchor is then 1: not the paper''s row 5, see README)'
set:
  loss: {use_depth: false}
