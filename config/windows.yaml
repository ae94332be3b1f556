# Bags -> window cache (`biview-touch windows`): keys read by biview_touch_ros.data.windows_config,
# the build in biview_touch_ros.data.cache_writer. Times in ms, rates in Hz. Label rules live in
# config/labels.yaml.

model_config: model_small.yaml   # window length T comes from its `window` key (the model consumes T frames)
node_config: node.yaml           # TimeSynchronizer (biview_touch_ros.stream.sync) and window restart gap, shared with
                                 # the node: sync.slop_ms (8 ms, half a 60 Hz period), sync.regression_tolerance_ms
                                 # (500 ms: a stamp this much older than its side's newest is a regression, a
                                 # reset) and stale.timeout_s (0.5 s: a gap between consecutive paired frames
                                 # larger than this restarts the windows), so replay and training pair alike;
                                 # its frame_rate_tolerance (5 %) bounds a bag's paired-frame rate against
                                 # rate_hz (beyond it the bag is an error unless `--accept-rate`)
window: null                     # override T here (null: take it from model_config)
stride: 10                       # S, paired frames between consecutive windows (CLI --stride overrides)
rate_hz: 60.0                    # nominal glove frame rate: frame <-> ms conversion for horizons and wrist motion

topics:                          # CLI --left-topic / --right-topic / ... override
  left: /glove/left/taxels
  right: /glove/right/taxels
  left_force: /glove/left/force   # calibrated force, newtons per taxel (labels); null: no force labels
  right_force: /glove/right/force
  left_pose: /wrist/left/pose     # geometry_msgs/PoseStamped (wrist-motion labels); null: none
  right_pose: /wrist/right/pose

force_match_ms: 1.0              # a taxel frame's force sample must be stamped within this (else: label missing)
pose_max_gap_ms: 50.0            # wrist poses are interpolated only between samples at most this far apart

budgets:                         # session-level label budgets (biview_touch_ros.data.budgets)
  fractions: [0.05, 0.10, 0.25]
  seed: 0

write_chunk_windows: 128         # windows buffered in RAM before each write to the cache
