# `biview-touch view` (console script `view_node`): the live browser view of the inference node.
# A ROS node subscribing to the node's outputs and the two glove topics, serving a page on host:port.
# Meaning, units and bounds: biview_touch_ros/ros/view_state.py (ViewSettings). --host / --port override.
host: 127.0.0.1             # interface the HTTP server binds (127.0.0.1: this machine only)
port: 8765                  # 0 = any free port (printed at start-up)
node: /inference_node       # the inference node whose ~/prediction, ~/model_info and /diagnostics are shown
left_topic: left/taxels     # glove topics (relative names: remap with --ros-args -r left/taxels:=/my/left)
right_topic: right/taxels
input_type: image           # wire type of the glove topics (as the node's input_type)
calibration_path: ""        # raw integer input types: counts -> readings by this calibration ("" = none)
layout_path: ""             # "" = the shipped config/hand_layout.yaml (another glove: its layout file)
intensity_full_scale: 1.0   # a reading of this value is the top of the heat map's colour scale (0 = per-frame max)
push_rate_hz: 20.0          # state pushed to every browser this often (server-sent events)
history_s: 10.0             # contact / transition time plot span
history_points: 2000        # bound on the plot's kept points (per series)
stale_timeout_s: 0.5        # a glove (or the predictions) silent this long is shown stale
diagnostics_stale_s: 3.0    # /diagnostics silent this long: the node's health is shown as unknown
send_timeout_s: 2.0         # a browser that takes no data for this long is disconnected (never waited on)
max_clients: 16             # concurrent event streams; more are refused with 503
qos_depth: 5                # history depth of the subscriptions (best effort: the view never slows a publisher)
taxel_decimals: 3           # taxel readings in the JSON state are rounded to this many decimals
