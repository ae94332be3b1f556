# Pretraining settings of the masking experiment: config/train_small.yaml with the p_distractor = 0.9
# objective, 2 epochs (what fits a session next to other work on one core). Run from the repository
# root (the objective path is relative to the working directory):
#   biview-touch pretrain CACHE --out RUN --config config/train_small_mask90.yaml --variant cross|within
extends: train_small.yaml
objective: config/objective_mask90.yaml
epochs: 2
