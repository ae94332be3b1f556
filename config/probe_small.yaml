# Probe settings used for the shipped small model (models/MODEL_CARD.md): config/probe.yaml with the
# evaluation splits capped so probing three backbones + two raw baselines fits a 2-core CPU budget.
# Loaded by biview_touch_ros.train.probe.ProbeSettings; unknown or missing keys are errors.
budgets: [0.05, 0.10, 0.25]   # fractions of TRAIN sessions (nested; data/budgets.py)
budget_seed: null             # null = the cache's budget seed (config/windows.yaml budgets.seed)
head_seeds: [0, 1, 2]         # independently initialised heads per (method, budget); results = mean +- std
tasks: [phase, contact, transition, wrist, force]
eval_splits: [test, heldout_task]   # splits the trained heads are scored on (missing splits are skipped)
max_eval_windows: 1200        # cap per eval split (evenly spaced subset) to fit the CPU budget
steps: 100                    # optimizer steps per head training (same for every budget; halved for the CPU budget)
batch_size: 64
lr: 1.0e-3                    # AdamW
weight_decay: 1.0e-4
class_weighting: balanced     # balanced (inverse class frequency in the subset) | none
class_weight_cap: 10.0        # largest class / positive weight
loss_weights: {phase: 1.0, contact: 1.0, transition: 1.0, wrist: 1.0, force: 1.0}
feature_dtype: float16        # storage of the cached frozen features (float16 | float32)
feature_batch: 32             # windows per backbone forward when caching features
compute_dtype: float32        # float32 | bfloat16 (CPU autocast for backbone forwards)
readouts:                     # readout protocols per backbone decoder kind (train/readouts.py)
  cross: [bilateral]
  dense: [bilateral]
  within: [per_hand, bilateral]
baselines:                    # supervised from raw input, same subsets, steps and optimizer
  raw_mlp: {token_dim: 8}                                   # capacity-matched to the heads' budget
  dual_cnn: {channels: [32, 64], kernel: 5, fusion_hidden: 128}   # ~3x the heads' size (seed: 1.6M vs 193K)
export:                       # heads shipped inside the exported checkpoint (--export)
  budget: 0.25                # label budget of the exported heads (1.0 = every train session)
  seed: 0
