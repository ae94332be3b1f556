# Frozen-feature probing (biview-touch probe): readout heads on identical session-level label subsets
# for every method, plus supervised raw-input baselines trained end to end on the same subsets.
# Loaded by biview_touch_ros.train.probe.ProbeSettings; unknown or missing keys are errors.
budgets: [0.05, 0.10, 0.25]   # fractions of TRAIN sessions (nested within a draw; task x role stratified, data/budgets.py)
budget_seed: null             # null = the cache's budget seed (config/windows.yaml budgets.seed)
budget_draws: 3               # independent draws of the labelled sessions (CIs are over draws x head seeds)
head_seeds: [0, 1, 2]         # independently initialised heads per (method, visibility, draw, budget)
tasks: [phase, contact, transition, wrist, force]
eval_splits: [test, heldout_task]   # splits the trained heads are scored on (missing splits are skipped)
max_eval_windows: 600         # cap per eval split (evenly spaced subset, 0 = all windows)
visibilities: [full, region, hand]  # target visibility (seed: full / masked region / masked hand)
visibility_seed: 0            # seed of the region masks (one fixed mask per window and target hand)
val_fraction: 0.2             # of each budget's labelled sessions, held out for early stopping and the lr choice
max_steps: 3000               # optimizer steps at most per head training
eval_every: 25                # steps between validation-loss evaluations
patience: 6                   # evaluations without improvement before stopping (best state restored)
lr_grid: [3.0e-4, 1.0e-3, 3.0e-3]   # AdamW learning rates; chosen on validation (draw 0, first head seed)
batch_size: 64
weight_decay: 1.0e-4
class_weighting: balanced     # balanced (inverse class frequency in the subset) | none
class_weight_cap: 10.0        # largest class / positive weight
loss_weights: {phase: 1.0, contact: 1.0, transition: 1.0, wrist: 1.0, force: 1.0}
feature_dtype: float16        # storage of the cached frozen features (float16 | float32)
feature_batch: 32             # samples per backbone forward when caching features
compute_dtype: float32        # float32 | bfloat16 (CPU autocast for backbone forwards)
readouts:                     # readout protocols per backbone decoder kind (train/readouts.py)
  cross: [bilateral]
  dense: [bilateral]
  within: [per_hand, bilateral]
baselines:                    # supervised from raw input, same subsets, protocol and optimizer
  raw_mlp: {token_dim: 8}                                   # capacity-matched to the heads' budget
  dual_cnn: {channels: [32, 64], kernel: 5, fusion_hidden: 128}   # ~3x the heads' size (seed: 1.6M vs 193K)
random_init:                  # control row: the first backbone's architecture, never trained (same input stats)
  enabled: true
  seed: 0
export:                       # heads shipped inside the exported checkpoint (--export), temperature-calibrated
  budget: 0.25                # label budget of the exported heads (1.0 = every train session)
  seed: 0
