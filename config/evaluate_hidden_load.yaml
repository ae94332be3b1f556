# Evaluation of the hidden-load experiment (config/probe_hidden_load.yaml: tasks phase + hidden_load,
# visibilities region + hand, no `full`): config/evaluate_small.yaml with the interventions on the
# probed visibilities only (they score hidden_load too: how much of it survives a wrong or absent
# source), no dependence maps (they do not depend on the probe; the shipped report has them), and the
# hidden-load claims at the claims' split / visibility / budget (region, 5 % labels).
# Stages that need full-visibility heads or other tasks (transitions, force, calibration) are skipped
# by `evaluate` with a note. An overlay: keys here are deep-merged over evaluate_small.yaml.
# Loaded by biview_touch_ros.train.evaluate.EvaluateSettings; unknown or missing keys are errors.
extends: evaluate_small.yaml
interventions:
  visibilities: [region, hand]
  names: [paired, cross_session_matched_phase, cross_session_mismatched_phase, temporal_shift,
          region_permutation, zero_source, no_cross_attention]
dependence:
  methods: []
claims:
  hidden_load_metric: hidden_load.r2
  # Decided before the shards were scored: `hand` is the primary condition (the whole target hand is
  # hidden, so its load can come only from the other hand); `region` is secondary (the own hand's
  # other regions already predict a hidden group: ridge R² ~0.95 at p = 0, models/report/mask_incentive.md).
  hidden_load_visibilities: [hand, region]
  hidden_load_no_gain_margin: 0.02   # R²: the uncoupled-task gain must stay below this
