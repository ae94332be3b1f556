"""When value checks inside ``forward`` may run (no ROS, no model code).

A check such as ``bool((hand_t > 1).any())`` reads a tensor's values: eagerly it is a clear error
for bad input, but under ``torch.compile`` it is a graph break, under ``torch.export`` / ONNX export
an unsupported data-dependent branch, and under ``torch.jit.trace`` a constant baked into the trace.
Shape and dtype checks are static and always run; value checks go through :func:`value_checks_enabled`.
"""

from __future__ import annotations

import torch


def value_checks_enabled() -> bool:
    """False while torch compiles, exports, traces or scripts the model (value checks are skipped)."""
    return not (torch.compiler.is_compiling() or torch.compiler.is_exporting() or torch.jit.is_tracing()
                or torch.jit.is_scripting())
