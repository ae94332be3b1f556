# Evaluation (biview-touch evaluate): metrics of every probed readout, source-context interventions,
# force under target masking, future transitions on the held-out task, region dependence maps.
# Loaded by biview_touch_ros.train.evaluate.EvaluateSettings; unknown or missing keys are errors.
main_method: biview           # backbone name (from `probe --backbone NAME=...`) the report headlines
reference_methods: [within/per_hand, within/bilateral]   # frozen SSL baselines for the relative-gain claim
sync_ablation: {with: biview, without: no_sync}           # backbone names of the L_sync ablation pair
layout_ablation: {with: biview, without: no_layout}       # and of the L_layout pair
compute_dtype: float32        # float32 | bfloat16 (CPU autocast) for intervention forwards
batch_size: 32                # windows per forward
interventions:
  methods: [biview]           # backbones that get the full grid (absent ones are skipped); the sync / layout
                              # ablation partners always get paired + temporal_shift / region_permutation (full)
  split: test
  budget: 0.25                # heads of this label budget (every draw x head seed, per visibility) stay fixed
  max_windows: 64             # evenly spaced subset of the split (0 = all); cost ~ windows x names x visibilities
  visibilities: [full, region, hand]
  names: [paired, cross_session_matched_phase, cross_session_mismatched_phase, cross_session_matched_motion,
          cross_session_mismatched_motion, temporal_shift, region_permutation, zero_source, no_cross_attention]
  same_task: true             # cross-session donors come from the same task (falls back to any task)
  shift_frames: 120           # whole-source temporal shift (frames; the seed uses 120)
  seed: 0
transitions:                  # future contact transition on the held-out task (seed Table "future transition")
  split: heldout_task
  names: [paired, zero_source, no_cross_attention]
force:                        # force regression under target masking (seed Table "force")
  split: test
  visibilities: [region, hand]
dependence:                   # per-region dependence maps vs the corpus's ground-truth coupling
  methods: [biview]
  tasks: [block_handover, peg_insertion, dual_inserts]   # [] = every task
  windows_per_group: 4        # windows per (task, active hand) group, evenly spaced over its sessions
                              # (cost per window and direction ~ (1 + controls) x (13 encoder + 132 decoder passes))
  controls: 2                 # random-initialisation control models (the seed uses 3)
  repeats: 50                 # split-half repeats
  batch_size: 8
  seed: 0
calibration:                  # temperature per head, fitted on each probe run's validation sessions, scored here
  split: test
  budget: 0.25
  methods: []                 # backbone names ([] = every frozen method)
claims:                       # claims.json (train/claims.py): holds is computed from the 95 % CI
  split: test
  visibility: region          # target visibility of the label-efficiency claims (the seed's masked condition)
  budget: 0.05
  random_init: random_init    # the control row written by `probe` (random_init.enabled)
  coupling_metric: phase.bacc
  no_gain_margin: 2.0         # pp: "no gain on uncoupled tasks" holds when the CI's upper end is below this
  calibration_tasks: [phase, contact, transition, wrist]
  hidden_load_metric: hidden_load.r2  # the hidden-load claims (probe-only task hidden_load; R² differences)
  hidden_load_visibilities: [region]  # masked visibilities the hidden-load claims are made at (one entry each)
  hidden_load_no_gain_margin: 0.02    # R²: "no hidden-load gain on uncoupled tasks" holds when the CI's upper end is below this
  # the mechanism claim hidden_load_needs_synchronized_source: R² with the synchronized source minus R² with
  # each of these sources (entries missing from interventions.names are reported as n/a)
  hidden_load_source_interventions: [temporal_shift, cross_session_matched_phase]
