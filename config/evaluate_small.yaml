# Evaluation settings of the shipped small model (models/MODEL_CARD.md): config/evaluate.yaml with
# smaller intervention / dependence-map samples to fit the 2-core CPU budget. An overlay: keys here
# are deep-merged over evaluate.yaml.
# Loaded by biview_touch_ros.train.evaluate.EvaluateSettings; unknown or missing keys are errors.
extends: evaluate.yaml
interventions:
  max_windows: 48             # evenly spaced subset of the split (CPU budget of the shipped run)
dependence:
  windows_per_group: 8        # windows per (task, active hand) group
  repeats: 20                 # split-half repeats
