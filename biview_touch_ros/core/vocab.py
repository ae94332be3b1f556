"""Names shared by every floor: class names of the label heads and compute-dtype names.

One table per fact. Label functions (``data.labels``), heads (``model.heads``), serving, reports and
the node all read these; nothing else spells them.
"""

from __future__ import annotations

__all__ = ["AUTO_DTYPE", "COMPUTE_DTYPES", "DTYPE_CHOICES", "PHASE_CLASSES", "WRIST_CLASSES"]

#: 6-way contact phase, in the order of the phase head's outputs (seed paper, Table of phases).
PHASE_CLASSES: tuple[str, ...] = ("no_contact", "stable_contact", "onset", "loading", "unloading", "release")
#: 4-way bimanual wrist motion, in the order of the wrist head's outputs.
WRIST_CLASSES: tuple[str, ...] = ("stationary", "left_only", "right_only", "bilateral")

#: dtype names a model can compute in.
COMPUTE_DTYPES: tuple[str, ...] = ("float32", "bfloat16")
#: "pick one for this CPU" (bf16 where the CPU has native bf16, else fp32).
AUTO_DTYPE = "auto"
#: what a dtype setting that allows automatic choice accepts.
DTYPE_CHOICES: tuple[str, ...] = (AUTO_DTYPE, *COMPUTE_DTYPES)
