"""Train: self-supervised pretraining, frozen-feature probes, evaluation (metrics, interventions, dependence maps,
claims, reports) and bag replay with scoring.

May import: ``core``, ``stream``, ``model``, ``data``, ``serving``. Not ``ros`` (independent of it), no ROS.
"""
