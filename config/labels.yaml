# Label rules of biview_touch_ros.data.labels — the one implementation used by the window builder,
# the trainer and the evaluation tools. Values follow the seed paper ("Datasets and Protocol" and
# the table "Force-derived interaction-phase rules"); they are read here, never hard-coded.
#
# Force: calibrated newtons per taxel; a hand's force is the SUM over its taxels (newtons).
phase:
  contact_threshold_newtons: 0.1   # c = log(1 + 0.1): contact when mean log(1 + F) >= c
  delta: 0.1                       # |L - E| <= delta -> stable contact (log(1 + N) units)
  edge_frames: 15                  # E / L = mean log(1 + F) over the first / last 15 frames of a window
wrist:
  window_ms: 500                   # motion measured over the final 500 ms of the window
  displacement_m: 0.02             # active if ||p_end - p_start|| > 0.02 m ...
  rotation_rad: 0.15               # ... or the rotation angle of q_start^-1 q_end > 0.15 rad
transition:
  horizons_ms: [100, 250, 500, 1000]
  # Per-frame contact state at frame k = mean log(1 + F) over frames (k - s, k] >= c. With s equal to
  # phase.edge_frames the state at a window's last frame is exactly window_contact of that window.
  smoothing_frames: 15
