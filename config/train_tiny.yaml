# Pretraining settings for tests: the `tiny` model, a few dozen steps on a tiny cache.
# Same keys as config/train_small.yaml (documented there).
model: tiny
objective: null
variant: cross
seed: 0
split: train
steps: 40
epochs: null
batch_size: 4
lr: 2.0e-3
weight_decay: 0.05
betas: [0.9, 0.999]
warmup_steps: 2
min_lr_ratio: 0.1
grad_clip: 1.0
delta_min_shift_frames: 20
delta_source: independent
stats_windows: 64
std_floor_ratio: 0.01
log_every: 2
checkpoint_every: 10
snapshot_every: 0
dtype: float32
probe_every: 0
probe_windows: 32
probe_split: val
plateau_patience: 0
