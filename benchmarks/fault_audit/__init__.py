"""Fault-audit cases (``python benchmarks/fault_audit/run.py``): one ``cases_<area>.py`` module per area."""
