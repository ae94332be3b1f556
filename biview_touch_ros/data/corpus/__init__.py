"""Synthetic bimanual glove corpus, written as rosbag2 bags like a real glove rig records them.

Modules: ``config`` (corpus YAML -> frozen ``CorpusSettings``, on :mod:`biview_touch_ros.core.schema`),
``program`` + ``tasks`` (BVT-20-like task programs and their cross-hand coupling ground truth),
``physics`` (contact/load model),
``motion`` (wrist poses), ``sensor`` (piezoresistive readings, device clocks), ``session``
(one session as arrays), ``plan`` (sessions, participants, splits), ``cdr`` + ``writer`` (bags),
``generate`` (orchestration, manifest, the ``biview-touch corpus`` command). No ROS imports.
"""
