# ROS parameters of the package's nodes (`--ros-args --params-file config/node.yaml`).
# These are also the defaults the nodes declare: every parameter is listed here, none is
# hard-coded. Meaning, units and constraints: biview_touch_ros/stream/settings.py (also shown by
# `ros2 param describe`). Topics are remapped with `-r`, e.g. `-r left/taxels:=/my_glove/left`.
# The inference node's window, stride, sync.* (with frame_rate_hz: the minimum frame spacing of
# rate-aware settling) and stale.timeout_s are its StreamSettings, shared with `biview-touch replay`
# and the window cache (config/windows.yaml node_config).
inference_node:
  ros__parameters:
    model_path: ""            # "" = the shipped models/biview_small.pt; runtime change = hot swap
    layout_path: ""           # "" = the shipped config/hand_layout.yaml (another glove: its own file)
    device: cpu               # cpu | cuda | cuda:N | mps
    dtype: float32            # float32 | bfloat16
    runtime: torch            # torch | torch-compile | openvino | auto: the fastest runtime at this dtype that
                              # passes the check vs eager fp32 on the checkpoint's reference window
                              # (config/runtimes.yaml); e.g. auto + bfloat16 -> OpenVINO bf16 on AMX CPUs
    runtime_cache_dir: ""     # converted / compiled models; "" = $BIVIEW_TOUCH_CACHE_DIR or ~/.cache/biview_touch_ros
    torch_threads: 1          # set once at start-up; 0 = torch default
    window: 60                # T frames; must equal the checkpoint's window
    stride: 5                 # paired frames between two inferences
    frame_rate_hz: 60.0       # nominal glove rate (diagnostics compare against it)
    frame_rate_tolerance: 0.05  # paired input rate vs the checkpoint's training rate: beyond 5 % -> WARN
    resample: false           # true: resample each glove to the checkpoint's rate (interpolation) before pairing
    input_type: image         # image (sensor_msgs/Image 32FC1 1xC) | float32_multiarray | raw ADC counts:
                              # uint8_multiarray | uint16_multiarray | int16_multiarray (need calibration_path)
    calibration_path: ""      # raw glove calibration YAML (e.g. config/calibration_example.yaml); "" = none
    oversize_factor: 2.0      # a message with > 2 x the values of a frame (C, or the wiring width) is dropped
                              # as oversized before it is converted
    oversize_release_s: 1.0   # 1 s after a glove's last oversized message its subscription is recreated (frees
                              # the DDS history buffers that message grew)
    input:                    # what a glove can report (README "When inputs go wrong"); raw counts are also
                              # checked against the calibration's adc.min_count..max_count
      reading_min: -1000.0    # a calibrated reading (model input units) below this, or NaN/inf -> out_of_range
      reading_max: 1000.0     # ... above this -> out_of_range (the shipped model reads ~0..1, the example
                              # calibration 0..20 N; 1e25 is no reading)
      saturation_window_frames: 120  # a raw glove's saturated share of taxels is measured over 2 s at 60 Hz
      saturation_warn_fraction: 0.25 # above 25 % saturated over that window -> WARN naming the hand
    qos:
      profile: sensor_data    # sensor_data (best effort) | reliable
      depth: 10               # messages DDS keeps per glove subscription (and for the outputs): bounds the memory
                              # a burst of huge messages can pin (README "When inputs go wrong")
    sync:
      slop_ms: 8.0            # pair frames with |left - right| <= 8 ms (half a 60 Hz period)
      queue_size: 120         # per-side bound: 2 s at 60 Hz
      regression_tolerance_ms: 500.0  # older than the side's newest by more -> regression (reset once confirmed)
      outlier_ms: 1000.0      # newer than the side's newest by more -> a jump (a stamp of +1 h)
      outlier_confirm_frames: 3   # a jump / regression is real after 3 consecutive frames; fewer -> bad_stamp
      rate_aware: true        # release a pair once no admissible later frame can be nearer (no one-period wait)
      jitter_ms: 4.0          # a glove's consecutive stamps are >= 1/frame_rate_hz - 4 ms apart (12.7 ms at 60 Hz)
    stale:
      timeout_s: 0.5          # no frame for 0.5 s -> that glove is stale
      policy: stop            # stop | flag
      check_period_s: 0.05
    inference:
      warmup_iterations: 2
    diagnostics:
      period_s: 1.0
      latency_samples: 1000
      min_rate_fraction: 0.5  # input below half the nominal rate -> WARN
      stall_warn_s: 0.5       # frames arrive, no pair / prediction (beyond a window fill) for 0.5 s -> WARN
      stall_error_s: 5.0      # ... for 5 s -> ERROR
      drop_window_s: 1.0      # drop fractions over the last 1 s
      drop_fraction_warn: 0.1 # > 10% of a glove's frames dropped in the window -> WARN (per reason)
      drop_error_after_s: 5.0 # ... for 5 s -> ERROR
      output_error_hold_s: 2.0  # a non-finite model output is withheld; inference ERROR until 2 s after the last
    markers:
      enabled: true
      max_rate_hz: 10.0
      frame_id: biview_hands
      hand_spacing_m: 0.25
      intensity_full_scale: 1.0   # corpus readings are ~0..1 (piezoresistive, saturating)
      point_size_m: 0.006
      region_size_m: 0.02
      text_height_m: 0.02
    autostart: true           # walk to active without a lifecycle manager
    log_throttle_s: 5.0

glove_sim_node:
  ros__parameters:
    corpus_config: corpus_small.yaml   # config/<name> or a path
    rate_hz: 0.0              # 0 = the corpus config's rate (60 Hz)
    seed: -1                  # -1 = the corpus config's seed
    tasks: ""                 # comma-separated task names; "" = all
    start_session: 0
    input_type: image         # image | float32_multiarray | uint8/uint16/int16_multiarray (raw counts)
    calibration_path: ""      # for the integer types: readings -> counts by this calibration's inverse
    qos:
      profile: sensor_data
      depth: 10
    publish_force: false
    publish_wrist: true
    ground_truth_window: 60   # T of the ~/ground_truth labels (= the node's window)
    tick_hz: 250.0
    max_catchup_messages: 200
