"""Training and evaluation: pretraining, probing, metrics, interventions, reports (no ROS)."""
