# Probe settings of the hidden-load experiment: does a frozen backbone carry the load of the target
# hand's HIDDEN regions (the probe-only task `hidden_load`, biview_touch_ros/data/hidden_load.py: the
# mean raw reading over the hidden taxel-time cells), which on coupled tasks only the other hand can
# supply? config/probe_small.yaml with the tasks cut to phase (the anchor of the existing claims) and
# hidden_load, and the masked visibilities only (under `full` nothing is hidden), so a shard is cheap.
# An overlay: keys here are deep-merged over probe_small.yaml (and probe.yaml below it).
# Loaded by biview_touch_ros.train.probe.ProbeSettings; unknown or missing keys are errors.
extends: probe_small.yaml
tasks: [phase, hidden_load]
visibilities: [region, hand]
budgets: [0.05, 0.25]
loss_weights: {hidden_load: 1.0}
