# `biview-touch demo`: simulated gloves + the inference node as separate processes over DDS.
# The node's and the simulator's own parameters come from config/node.yaml; the entries under
# node_parameters / sim_parameters are `-p name:=value` overrides for the demo only.
duration_s: 20.0            # live view length, counted from the moment the node is active
model: ""                   # "" = the shipped models/biview_small.pt (--model overrides)
domain_range: [120, 232]    # the demo picks a free ROS_DOMAIN_ID in this range (Fast DDS max: 232)
domain_probe_s: 0.5         # listen this long for other nodes before taking a domain
domain_attempts: 6
startup_timeout_s: 90.0     # node + simulator must be up within this (model load, warm-up)
refresh_s: 0.5              # live view redraw period on a terminal
plain_period_s: 2.0         # status line period when stdout is not a terminal
ground_truth_match_ms: 8.0  # a prediction is compared with the simulator's label within this of its stamp
stop_grace_s: 5.0           # SIGINT -> SIGTERM -> SIGKILL escalation per child
node_parameters:
  stride: 5
  markers.enabled: true
sim_parameters:
  corpus_config: corpus_small.yaml
  publish_wrist: true
