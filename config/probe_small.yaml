# Probe settings of the quick CPU run behind models/report (models/MODEL_CARD.md): config/probe.yaml with
# two budgets, a two-point lr grid and capped evaluation splits, so that probing four backbones x three
# visibilities x three draws x three head seeds fits a 2-core CPU budget (the run trains only the raw_mlp
# baseline: `--baselines raw_mlp`). An overlay: keys here are deep-merged over probe.yaml.
# Loaded by biview_touch_ros.train.probe.ProbeSettings; unknown or missing keys are errors.
extends: probe.yaml
budgets: [0.05, 0.25]
max_eval_windows: 300
max_steps: 1500
eval_every: 25
patience: 4
lr_grid: [1.0e-3, 3.0e-3]
