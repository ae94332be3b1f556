"""Serving: the frozen inference module, checkpoints, the reference window, runtimes (torch, torch-compile,
OpenVINO) checked against eager fp32 and their settings, export artefacts, the ``Predictor``, latency benchmarks.

May import: ``core``, ``stream``, ``model``, ``data``. No ROS.
"""
