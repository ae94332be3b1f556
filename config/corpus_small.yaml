# BiView-Touch synthetic corpus: SMALL (tests, demos): the training corpus's tasks, sensor and rig
# (corpus_train.yaml) at a few minutes of recording, so that it writes in seconds.
#
#   biview-touch corpus --config corpus_small.yaml --out DIR
#
# One session per task x role configuration (20 sessions of ~15-20 s), 6 participants; the test
# participants get one session of every task (task x role would leave no training session).
extends: corpus_train.yaml

corpus:
  name: biview_synth_small
  seed: 7
  hours: 0.05
  participants: 6
  session_duration_s: [14, 20]
  session_gap_s: [60, 300]
  idle_start_s: [1.0, 2.0]
  idle_end_s: [1.0, 2.0]

splits:
  test_participants: 2
  val_fraction: 0.15
  test_coverage: task
