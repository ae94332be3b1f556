# BiView-Touch synthetic bimanual glove corpus: the TRAINING corpus (about 2 hours of recording).
#
#   biview-touch corpus --config corpus_train.yaml --out DIR        (corpus_small.yaml extends this)
#
# Everything the generator can tune lives in this file; the code holds only the structure of the
# task programs (data/corpus/tasks.py). Units are in the key names: _s seconds, _m metres,
# _rad radians, _n newtons, _hz hertz. [lo, hi] pairs are uniform ranges, sampled per session,
# participant or event. Unknown keys and out-of-range values are rejected with the key's name.

corpus:
  name: biview_synth_train
  seed: 20250101
  hours: 2.4                     # target recorded hours (at least one session per task x role)
  participants: 12               # P01..P12
  storage: mcap                  # mcap | sqlite3
  layout: hand_layout.yaml       # config/ name or path
  session_duration_s: [12, 20]   # short sessions (~540): 5 % of train (>= 18 sessions) holds every task x role
  start_epoch_s: 1735722000      # recording clock of the first session (2025-01-01 09:00 UTC)
  session_gap_s: [300, 1800]     # between the planned end of a session and the next start
  idle_start_s: [1.0, 2.0]       # no contact, no motion at the start of a session
  idle_end_s: [1.0, 2.0]
  cycle_gap_s: [1.0, 2.5]        # rest between repetitions of a task program

splits:
  heldout_task: buckle_fastening # like the seed's T17: excluded from pretraining and probe training
  test_participants: 2           # the last N participants: their sessions form the test split
  val_fraction: 0.1              # of the remaining sessions (one per task first)
  test_coverage: task_role       # none | task | task_role: the test participants get >= 1 session of each

glove:
  rate_hz: 60
  topics: {left_taxels: /glove/left/taxels, right_taxels: /glove/right/taxels,
           left_force: /glove/left/force, right_force: /glove/right/force}
  frame_ids: {left: left_glove, right: right_glove}
  clock_offset_s: [0.0, 0.004]   # each glove's sample-clock phase in a session
  stamp_jitter_s: 0.0003         # std of header.stamp jitter around the sample clock
  stamp_jitter_max_s: 0.0015     # jitter clip (must stay below half a period)
  transport_delay_s: [0.0002, 0.003]  # bag log time = stamp + delay
  drop_rate: 0.003               # independent frame drops (both topics of a glove)
  burst_rate_hz: 0.01            # onsets of dropout bursts per second
  burst_frames: [3, 15]
  qos: {reliability: best_effort, durability: volatile, depth: 10}

tracker:
  rate_hz: 90
  topics: {left: /wrist/left/pose, right: /wrist/right/pose}
  frame_id: tracker
  clock_offset_s: [0.0, 0.011]
  stamp_jitter_s: 0.0004
  stamp_jitter_max_s: 0.002
  transport_delay_s: [0.0005, 0.003]
  drop_rate: 0.002
  position_noise_m: 0.0003       # white tracker noise
  rotation_noise_rad: 0.002
  home:                          # tracker frame: x to the right, y forward, z up; palms down
    left: {position_m: [-0.20, 0.30, 0.12], rpy_rad: [3.14159, 0.0, 0.0]}
    right: {position_m: [0.20, 0.30, 0.12], rpy_rad: [3.14159, 0.0, 0.0]}
  qos: {reliability: reliable, durability: volatile, depth: 100}

participant:
  gain: [0.8, 1.25]              # sensor gain (glove fit), scales force in the response
  force_scale: [0.8, 1.25]       # how firmly they grasp
  speed: [0.85, 1.2]             # durations are divided by this
  tremor_pos_m: [0.0003, 0.001]  # physiological wrist tremor (per axis)
  tremor_rot_rad: [0.002, 0.006]
  force_tremor: [0.01, 0.03]     # relative force tremor while in contact

contact:
  touch_s: [0.06, 0.15]          # first touch, up to touch_fraction of the peak
  touch_fraction: [0.08, 0.2]
  release_s: [0.05, 0.15]        # last touch_fraction down to zero
  blob_sigma_m: [0.006, 0.012]   # width of a contact blob within a region
  blob_floor: 0.05               # share of a region's load spread evenly over its taxels
  blob_jitter_m: 0.002           # blob centre jitter around a random taxel of the region
  tremor_hz: [2.0, 8.0]
  tremor_components: 4
  coupling_gate_n: 0.3           # region force at which a contact fully transmits coupled load

wrist_load:                      # the held object's inertial + tilt load on the carrying contacts (physics.py)
  mass_kg: [0.2, 0.5]            # per session and carrying role (a task's wrist_load.mass_kg overrides)
  gravity_m_s2: 9.81
  normal: [0.0, 0.0, 1.0]        # hand-canonical (medial, forward, up) grasp normal at home: the hand bears the weight
  gate_n: 0.3                    # carrying force at which the load passes fully

choreography:
  support_jitter_s: [-0.25, 0.25]  # every support-role event (contact, release, move) shifted by its own offset

stats:                           # corpus_stats.json (data/corpus/stats.py); not part of the bag content
  smooth_s: 0.1                  # moving average of the region signals
  baseline_quantile: 0.02        # per-session region baseline
  xcorr_max_lag_s: 0.5
  ridge_lag_s: [-0.3, 0.3]       # feature lags (own and other hand), must include 0
  ridge_lag_step_s: 0.1
  ridge_alpha: 0.1               # per standardized feature
  frame_step: 2                  # every 2nd frame is a ridge sample
  min_target_std: 0.05           # skip target regions that barely move in the score half
  highpass_s: 1.0                # wrist trace: detrend window
  contact_n: 0.3                 # wrist trace: hand force (force topic) that counts as holding

motion:
  reach_direction: [0.5, 0.85, -0.15]  # (medial, forward, up): towards the work space before the midline
  tremor_hz: [0.5, 3.0]
  tremor_components: 3

sensor:
  f0_n: 0.25                     # r = 1 - exp(-gain F / f0): per-taxel force scale of the response
  f0_spread: 0.2                 # lognormal sigma of f0 across taxels
  crosstalk: 0.06                # fraction of neighbour force leaking into a taxel
  crosstalk_radius_m: 0.0095
  crosstalk_sigma_m: 0.005
  offset: [0.0, 0.03]            # per-session, per-taxel baseline
  drift_per_min: 0.004           # std of per-taxel linear drift (reading units per minute)
  common_drift: 0.01             # amplitude of slow common-mode drift
  common_drift_period_s: [40, 150]
  noise_std: 0.004
  dead_fraction: [0.0, 0.02]     # taxels reading 0
  saturated_fraction: [0.0, 0.005]  # taxels stuck at 1
  adc_bits: 12

# --------------------------------------------------------------------------------------------
# Task programs (families in data/corpus/tasks.py). Grasps map region -> share (normalized).
# coupling: per direction a lag range and blocks; a block passes `gain` x (source block force)
# to the target block, split evenly over its regions (negative = load sharing, positive =
# reaction), through regions in contact, `lag_s` later; `needs_contact: false` (reaction blocks
# only): the object is pushed into the other hand, so the load needs no prior contact there.
# Uncoupled families must have no blocks. wrist_load (optional): the roles whose contacts carry
# the task's object (default both) and its mass_kg range (default wrist_load.mass_kg).
tasks:
- name: block_handover
  family: handover
  bvt20: T07
  description: wooden block passed between the hands, alternating direction
  params:
    grasp: {thumb: 0.35, index: 0.35, middle: 0.2, distal_radial: 0.1}
    peak_n: [3.0, 6.0]
    load_s: [0.35, 0.6]
    unload_s: [0.3, 0.5]
    hold_s: [0.8, 1.6]
    overlap_s: [0.25, 0.5]
    present_m: [0.03, 0.06]
    reach_m: [0.08, 0.14]
    reach_s: [0.45, 0.8]
    reach_lag_s: [0.1, 0.3]
    lift_m: [0.05, 0.1]
    lift_s: [0.5, 0.8]
    transfers: [2, 4]
  coupling:
    lag_s: {support<-active: [0.12, 0.25], active<-support: [0.12, 0.25]}
    support<-active:
    - {target: [thumb], source: [thumb, index, middle], gain: -0.7}
    - {target: [index, middle], source: [thumb, index, middle], gain: -0.6}
    active<-support:
    - {target: [thumb], source: [thumb, index, middle], gain: -0.7}
    - {target: [index, middle], source: [thumb, index, middle], gain: -0.6}

- name: pouch_handover
  family: handover
  bvt20: T20
  description: soft pouch passed between the hands in a palm grasp, alternating direction
  params:
    grasp: {thumb: 0.2, index: 0.15, middle: 0.15, ring: 0.1, distal_central: 0.2, proximal_central: 0.2}
    peak_n: [2.0, 4.0]
    load_s: [0.5, 0.9]
    unload_s: [0.4, 0.7]
    hold_s: [0.8, 1.4]
    overlap_s: [0.3, 0.6]
    present_m: [0.03, 0.06]
    reach_m: [0.08, 0.14]
    reach_s: [0.5, 0.85]
    reach_lag_s: [0.1, 0.3]
    lift_m: [0.04, 0.08]
    lift_s: [0.5, 0.8]
    transfers: [2, 4]
  coupling:
    lag_s: {support<-active: [0.15, 0.3], active<-support: [0.15, 0.3]}
    support<-active:
    - {target: [distal_central], source: [distal_central, proximal_central, thumb], gain: -0.6}
    - {target: [proximal_central], source: [distal_central, proximal_central], gain: -0.5}
    - {target: [thumb], source: [index, middle], gain: -0.4}
    active<-support:
    - {target: [distal_central], source: [distal_central, proximal_central, thumb], gain: -0.6}
    - {target: [proximal_central], source: [distal_central, proximal_central], gain: -0.5}
    - {target: [thumb], source: [index, middle], gain: -0.4}

- name: supported_box
  family: supported_loading
  bvt20: T08
  description: support hand holds a box aloft while the active hand inserts and removes blocks
  params:
    hold_grasp: {distal_central: 0.2, proximal_central: 0.25, proximal_thenar: 0.15, proximal_hypothenar: 0.15,
                 index: 0.1, middle: 0.15}
    hold_peak_n: [5.0, 8.0]
    hold_load_s: [0.5, 0.9]
    hold_unload_s: [0.4, 0.7]
    press_grasp: {thumb: 0.4, index: 0.35, middle: 0.25}
    pull_grasp: {thumb: 0.5, index: 0.5}
    pull_peak_n: [2.0, 4.0]
    pull_load_s: [0.25, 0.45]
    pull_hold_s: [0.2, 0.4]
    pull_unload_s: [0.2, 0.35]
    materials:
    - {name: rigid, peak_n: [5.0, 9.0], load_s: [0.25, 0.4], hold_s: [0.4, 0.8], unload_s: [0.2, 0.35]}
    - {name: sponge, peak_n: [3.0, 5.0], load_s: [0.5, 0.8], hold_s: [0.5, 0.9], unload_s: [0.4, 0.6]}
    - {name: foam, peak_n: [2.0, 4.0], load_s: [0.6, 1.0], hold_s: [0.5, 0.9], unload_s: [0.5, 0.8]}
    lift_m: [0.08, 0.15]
    lift_s: [0.6, 1.0]
    gap_s: [0.3, 0.8]
    insert_depth_m: [0.02, 0.04]
    reach_m: [0.06, 0.12]
    reach_s: [0.4, 0.7]
  coupling:
    lag_s: {support<-active: [0.05, 0.12], active<-support: [0.05, 0.12]}
    support<-active:                 # the pressed box pushes into the holding palm, region by region
    - {target: [proximal_central], source: [index, middle], gain: 1.0}
    - {target: [distal_central], source: [thumb], gain: 0.8}
    - {target: [proximal_thenar, proximal_hypothenar], source: [thumb, index, middle], gain: 0.4}
    - {target: [ring, little], source: [index, middle], gain: 0.5, needs_contact: false}  # box tips into free fingers
    active<-support: []

- name: bar_lift
  family: bilateral_lift
  bvt20: T09
  description: wooden bar lifted with both hands, active hand re-grips, stabilization and placement
  params:
    grasp: {thumb: 0.15, index: 0.15, middle: 0.15, ring: 0.1, distal_radial: 0.1, distal_central: 0.15,
            proximal_thenar: 0.1, proximal_central: 0.1}
    grip_n: [1.5, 3.0]
    grip_load_s: [0.3, 0.5]
    grip_unload_s: [0.3, 0.5]
    active_load_n: [6.0, 10.0]
    support_load_n: [3.0, 5.0]
    reach_m: [0.08, 0.12]
    reach_s: [0.5, 0.8]
    reach_lag_s: [0.2, 0.5]
    settle_s: [0.3, 0.7]
    lift_m: [0.10, 0.20]
    lift_s: [0.7, 1.2]
    follow_lag_s: [0.1, 0.25]
    hold_s: [1.2, 2.5]
    regrip_s: [0.3, 0.6]
    regrip_overlap: [0.3, 0.7]
    sway_amp: [0.1, 0.25]          # the bar sways in the active hand; the support feels it through the bar
    sway_hz: [0.8, 1.6]
  coupling:
    lag_s: {support<-active: [0.15, 0.3], active<-support: [0.15, 0.3]}
    support<-active:
    - {target: [distal_central], source: [distal_central, proximal_central], gain: 0.9}
    - {target: [thumb], source: [thumb, index], gain: 0.7}
    - {target: [index, middle], source: [middle, ring], gain: 0.6}
    - {target: [little, distal_ulnar], source: [distal_central, proximal_central], gain: 0.8, needs_contact: false}
    active<-support:
    - {target: [distal_radial, proximal_thenar], source: [distal_central, proximal_central], gain: 0.4}

- name: peg_insertion
  family: insertion_holder
  bvt20: T01
  description: peg insertion with a holding hand; large- and small-angle failed attempts, insertion, removal
  params:
    hold_grasp: {thumb: 0.2, index: 0.15, middle: 0.15, proximal_thenar: 0.2, distal_radial: 0.15,
                 distal_central: 0.15}
    hold_peak_n: [4.0, 7.0]
    hold_load_s: [0.4, 0.7]
    hold_unload_s: [0.3, 0.6]
    press_grasp: {thumb: 0.35, index: 0.4, middle: 0.25}
    misaligned_grasps:
    - {index: 0.6, thumb: 0.25, middle: 0.15}
    - {thumb: 0.5, index: 0.3, distal_radial: 0.2}
    failed_attempts: [2, 2]
    attempt_tilt_rad: [0.2, 0.45]
    attempt_move_s: [0.3, 0.5]
    attempt_peak_n: [5.0, 9.0]
    attempt_load_s: [0.2, 0.35]
    attempt_hold_s: [0.1, 0.3]
    attempt_unload_s: [0.15, 0.3]
    backoff_m: [0.02, 0.04]
    retry_gap_s: [0.3, 0.7]
    insert_peak_n: [5.0, 8.0]
    insert_load_s: [0.4, 0.8]
    insert_hold_s: [0.8, 1.5]
    insert_unload_s: [0.3, 0.5]
    insert_depth_m: [0.02, 0.04]
    pull_grasp: {thumb: 0.5, index: 0.5}
    pull_peak_n: [3.0, 5.0]
    pull_load_s: [0.3, 0.5]
    pull_hold_s: [0.3, 0.6]
    pull_unload_s: [0.2, 0.4]
    reach_m: [0.06, 0.12]
    reach_s: [0.4, 0.7]
  coupling:
    lag_s: {support<-active: [0.05, 0.12], active<-support: [0.05, 0.12]}
    support<-active:
    - {target: [proximal_thenar], source: [index, middle], gain: 0.8}
    - {target: [thumb, distal_radial], source: [thumb], gain: 0.7}
    - {target: [proximal_central], source: [thumb, index, middle], gain: 0.5, needs_contact: false}  # receptacle pushed into the palm
    active<-support: []

- name: wrench_fastening
  family: rotational_tool
  bvt20: T12
  description: align a wrench, tighten a fastener in ratcheting strokes, then loosen it
  params:
    hold_grasp: {thumb: 0.15, index: 0.15, middle: 0.15, ring: 0.1, proximal_thenar: 0.15,
                 proximal_hypothenar: 0.15, distal_ulnar: 0.15}
    hold_peak_n: [4.0, 7.0]
    hold_load_s: [0.4, 0.7]
    hold_unload_s: [0.3, 0.6]
    tool_grasp: {thumb: 0.2, index: 0.25, middle: 0.2, ring: 0.1, distal_radial: 0.1, distal_central: 0.15}
    grip_n: [2.0, 4.0]
    grip_load_s: [0.3, 0.5]
    grip_unload_s: [0.3, 0.5]
    strokes: [3, 4]
    stroke_s: [0.6, 1.0]
    stroke_rad: [0.4, 0.8]
    stroke_peak_n: [5.0, 9.0]
    stroke_gap_s: [0.2, 0.5]
    return_s: [0.3, 0.5]
    support_counter_rad: [0.05, 0.15]
    torque_growth: 0.2             # peak grows by this factor per stroke while tightening (falls when loosening)
    stroke_shape: [0.6, 0.2, 0.2]  # load, hold, unload fractions of a stroke
    reach_m: [0.06, 0.12]
    reach_s: [0.4, 0.7]
  coupling:
    lag_s: {support<-active: [0.05, 0.1], active<-support: [0.05, 0.1]}
    support<-active:
    - {target: [proximal_hypothenar, distal_ulnar], source: [index, middle], gain: 0.9}
    - {target: [proximal_thenar], source: [distal_central], gain: 0.8}
    - {target: [little], source: [index, middle, distal_central], gain: 0.4, needs_contact: false}  # part twists into the little finger
    active<-support: []

- name: tray_transport
  family: transport
  bvt20: T19
  description: tray carried with both hands, empty and after successive carton load changes
  params:
    grasp: {distal_central: 0.2, proximal_central: 0.2, distal_radial: 0.1, distal_ulnar: 0.1,
            proximal_thenar: 0.1, proximal_hypothenar: 0.1, index: 0.1, middle: 0.1}
    grip_n: [1.0, 2.0]
    grip_load_s: [0.3, 0.5]
    grip_unload_s: [0.3, 0.5]
    empty_n: [3.0, 5.0]
    carton_n: [3.0, 5.0]
    load_changes: [2, 3]
    active_share: 0.55
    reach_m: [0.08, 0.12]
    reach_s: [0.5, 0.8]
    reach_lag_s: [0.15, 0.4]
    settle_s: [0.4, 0.8]
    lift_m: [0.08, 0.15]
    lift_s: [0.6, 1.0]
    follow_lag_s: [0.1, 0.25]
    carry_m: [0.2, 0.35]
    carry_s: [1.2, 2.0]
    load_change_s: [0.8, 1.5]
    sway_amp: [0.15, 0.3]
    sway_hz: [0.8, 1.6]
  coupling:
    lag_s: {support<-active: [0.1, 0.25], active<-support: [0.1, 0.25]}
    support<-active:
    - {target: [distal_ulnar, proximal_hypothenar], source: [distal_radial, proximal_thenar], gain: 1.0}
    - {target: [proximal_central], source: [distal_central, proximal_central], gain: 0.7}
    - {target: [ring, little], source: [index, middle], gain: 0.8, needs_contact: false}  # tray edge pressed into the fingers
    active<-support:
    - {target: [distal_central], source: [distal_central, proximal_central], gain: 0.35}

- name: asymmetric_motion
  family: asymmetric_motion
  bvt20: T13
  description: one hand manipulates a wooden block while the empty hand makes similar movements
  params:
    grasp: {thumb: 0.35, index: 0.3, middle: 0.2, distal_radial: 0.15}
    peak_n: [2.5, 5.0]
    load_s: [0.3, 0.6]
    unload_s: [0.3, 0.5]
    manipulations: [2, 4]
    move_m: [0.05, 0.12]
    move_rad: [0.2, 0.6]
    move_s: [0.5, 1.0]
    pause_s: [0.3, 1.0]
    mimic_scale: [0.6, 1.0]
    mimic_lag_s: [0.15, 0.4]
    brush_rate_hz: 0.12
    brush_n: [0.3, 1.0]
    brush_s: [0.1, 0.3]
    brush_regions: {thumb: 1, index: 1, middle: 1, ring: 1, little: 1}
    reach_m: [0.06, 0.12]
    reach_s: [0.4, 0.7]
  wrist_load: {roles: [active]}  # the block is in the active hand; the mimicking hand is empty (brushes carry nothing)
  coupling:
    lag_s: {support<-active: [0.0, 0.0], active<-support: [0.0, 0.0]}
    support<-active: []
    active<-support: []

- name: dual_inserts
  family: independent_inserts
  bvt20: T14
  description: each hand inserts and withdraws its own insert from a separate object, independently
  params:
    press_grasp: {thumb: 0.35, index: 0.4, middle: 0.25}
    pull_grasp: {thumb: 0.5, index: 0.5}
    peak_n: [3.0, 7.0]
    pull_peak_n: [2.0, 4.0]
    load_s: [0.3, 0.6]
    hold_s: [0.5, 1.2]
    unload_s: [0.2, 0.4]
    gap_s: [0.5, 4.0]
    pull_delay_s: [0.15, 0.6]
    pull_hold_s: [0.25, 0.6]
    insert_depth_m: [0.02, 0.04]
    start_spread_s: [0.0, 3.0]
    reach_m: [0.06, 0.12]
    reach_s: [0.4, 0.7]
  coupling:
    lag_s: {support<-active: [0.0, 0.0], active<-support: [0.0, 0.0]}
    support<-active: []
    active<-support: []

- name: buckle_fastening
  family: buckle
  bvt20: T17
  description: buckle handovers, a misaligned connection attempt, aligned fastening and separation
  params:
    grasp: {thumb: 0.4, index: 0.4, middle: 0.2}
    peak_n: [2.5, 5.0]
    load_s: [0.3, 0.5]
    unload_s: [0.25, 0.45]
    hold_s: [0.6, 1.2]
    overlap_s: [0.25, 0.45]
    present_m: [0.03, 0.05]
    reach_m: [0.07, 0.12]
    reach_s: [0.45, 0.75]
    reach_lag_s: [0.1, 0.3]
    transfers: [1, 2]
    misaligned_grasps:
    - {thumb: 0.6, index: 0.3, distal_radial: 0.1}
    failed_attempts: [1, 1]
    attempt_tilt_rad: [0.2, 0.4]
    attempt_move_s: [0.3, 0.5]
    attempt_peak_n: [4.0, 7.0]
    attempt_load_s: [0.2, 0.35]
    attempt_hold_s: [0.1, 0.25]
    attempt_unload_s: [0.15, 0.3]
    backoff_m: [0.015, 0.03]
    retry_gap_s: [0.3, 0.6]
    fasten_peak_n: [6.0, 10.0]
    fasten_load_s: [0.25, 0.45]
    fasten_unload_s: [0.1, 0.2]
    brace_fraction: 0.6
    button_grasp: {thumb: 1.0}
    button_peak_n: [3.0, 5.0]
    separate_m: [0.06, 0.12]
    separate_s: [0.5, 0.9]
    separate_n: [2.0, 4.0]
    separate_shape: [0.5, 0.3, 0.2]
    button_hold_s: [0.3, 0.6]
  coupling:
    lag_s: {support<-active: [0.08, 0.2], active<-support: [0.08, 0.2]}
    support<-active:
    - {target: [index, middle], source: [index, middle], gain: -0.4}
    - {target: [thumb], source: [thumb, index], gain: 0.5}
    active<-support:
    - {target: [index, middle], source: [index, middle], gain: -0.4}
