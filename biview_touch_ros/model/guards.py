"""When value checks and in-place shortcuts inside ``forward`` may run (no ROS, no model code).

A check such as ``bool((hand_t > 1).any())`` reads a tensor's values: eagerly it is a clear error
for bad input, but under ``torch.compile`` it is a graph break, under ``torch.export`` / ONNX export
an unsupported data-dependent branch, and under ``torch.jit.trace`` a constant baked into the trace.
Shape and dtype checks are static and always run; value checks go through :func:`value_checks_enabled`.

The same condition gates the in-place rewrites of intermediates that eager inference uses to save
allocations (``model/attention.py``: in-place GELU, residual adds and softmax when no gradient is
recorded): a graph capture (compile, export, ``torch.jit.trace`` -- which ``openvino.convert_model``
uses and re-runs under ``torch.no_grad`` to check the trace) always sees the plain out-of-place
graph, whatever the grad mode, so two captures of the same model give the same graph.
"""

from __future__ import annotations

import torch


def capturing() -> bool:
    """True while torch compiles, exports, traces or scripts the model (a graph is being captured)."""
    return (torch.compiler.is_compiling() or torch.compiler.is_exporting() or torch.jit.is_tracing()
            or torch.jit.is_scripting())


def value_checks_enabled() -> bool:
    """False while torch compiles, exports, traces or scripts the model (value checks are skipped)."""
    return not capturing()


def eager_shortcuts_enabled() -> bool:
    """True in plain eager execution: in-place rewrites of a module's own intermediates may be used."""
    return not capturing()
