# Pretraining settings for the shipped `small` model (biview-touch pretrain --config config/train_small.yaml).
# Loaded by biview_touch_ros.train.config.TrainConfig; unknown or missing keys are errors.
# Objective hyperparameters (margins, lambdas, p_distractor, EMA momentum) live in config/objective.yaml.
model: small              # model config name (config/model_<name>.yaml) or a YAML path
objective: null           # objective YAML path; null = the shipped config/objective.yaml
variant: cross            # cross | dense | within | no_sync | no_layout (see TrainConfig.variant)
seed: 0                   # model init, data order, masks, Delta sources and permutations derive from it
split: train              # window-cache split the backbone is pretrained on
steps: null               # optimizer steps (length of the LR and EMA-momentum schedules), or null and:
epochs: 20                # run length in epochs of the split: steps = ceil(epochs * windows / batch_size)
batch_size: 16            # global batch in windows (split evenly over DDP ranks); one direction per window
lr: 2.0e-4                # AdamW peak learning rate (seed)
weight_decay: 0.05        # AdamW weight decay on weight matrices (seed); biases / norms / embeddings: 0
betas: [0.9, 0.999]       # AdamW betas
warmup_steps: 30          # linear LR warm-up from 0, then cosine decay to min_lr_ratio * lr
min_lr_ratio: 0.05        # final LR as a fraction of the peak
grad_clip: 1.0            # global gradient-norm clip (0 = off)
delta_min_shift_frames: 60    # Delta source: same session, window end at least this many frames away
delta_source: independent     # independent (per window and step, encoded separately: 3B encoder windows) |
                              # batch_partner (same-session pairs in the batch: a partner's + source, 2B windows)
stats_windows: 512        # training windows used for the per-taxel input mean / std
std_floor_ratio: 0.01      # per-taxel std floor = this * median taxel std (dead taxels never divide by ~0)
log_every: 5              # steps between metrics-log lines
checkpoint_every: 100     # steps between resumable training-state saves (always at the end)
snapshot_every: 1000      # steps between kept backbone snapshots RUN/snapshots/step_NNNNNN.pt (0 = none)
dtype: auto               # auto (bfloat16 where the CPU has AMX-BF16 / AVX512-BF16, else float32: emulated bf16
                          # trained ~5x slower than fp32 on an AVX2-only CPU) | float32 | bfloat16 (bf16 compute
                          # copies, fp32 master weights: train/precision.py)
probe_every: 250          # steps between online probes (linear heads on frozen features; 0 = off)
probe_windows: 384        # fixed windows of probe_split the online probe uses (train / score by session halves)
probe_split: val          # cache split of the online probe (never the test split)
plateau_patience: 0       # stop after this many online probes without a better phase score (0 = never)
