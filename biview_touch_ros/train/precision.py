"""Mixed precision for CPU pretraining: bf16 compute copies of fp32 master modules.

``torch.autocast`` on CPU made pretraining *slower* (6.1 vs 11.5 windows/s): it re-casts every
weight and every LayerNorm input / output on each call. Here the forward and backward run on a
bf16 copy of the module (weights cast once per step, activations and their gradients in bf16,
matmul accumulation in fp32 inside oneDNN), while the optimizer, gradient clipping and the EMA
update act on the fp32 master weights:

    step:  copy.pull()                  # master fp32 -> copy bf16 (one cast per parameter)
           loss = f(copy, x.bf16())     # forward + backward in bf16
           copy.push_grads()            # copy.grad bf16 -> master.grad fp32
           optimizer.step()             # on the fp32 masters

The copy's buffers (e.g. input statistics) stay as they were copied; callers normalize inputs on
the master in fp32 and cast the result. Pure torch, no ROS.
"""

from __future__ import annotations

import copy

import torch
from torch import Tensor, nn

from biview_touch_ros.serving.runtimes import native_bf16

__all__ = ["AUTO", "ComputeCopy", "choose_dtype", "resolve_dtype"]

DTYPES = {"float32": torch.float32, "bfloat16": torch.bfloat16}
#: settings value: bf16 compute copies where the CPU has native bf16 arithmetic, else fp32
AUTO = "auto"


def choose_dtype(name: str, native: bool | None = None) -> str:
    """The compute dtype a run uses for the settings value ``name``.

    ``"auto"`` -> ``"bfloat16"`` where the CPU computes bf16 natively (AMX-BF16 / AVX512-BF16 in
    ``/proc/cpuinfo``, :func:`biview_touch_ros.serving.runtimes.native_bf16`), else ``"float32"``: without
    them bf16 is emulated and pretraining the small config ran ~5x *slower* than fp32 (Zen 3, AVX2
    only: 2.3 vs 11.0 windows/s within-hand, one core). ``native`` overrides the CPU check (tests).
    ``"float32"`` / ``"bfloat16"`` pass through; anything else is a ValueError.
    """
    if name == AUTO:
        has_bf16 = native_bf16("torch") if native is None else bool(native)
        return "bfloat16" if has_bf16 else "float32"
    resolve_dtype(name)
    return name


def resolve_dtype(name: str) -> torch.dtype:
    """``"float32"`` / ``"bfloat16"`` -> torch dtype (ValueError otherwise)."""
    if name not in DTYPES:
        raise ValueError(f"unknown compute dtype {name!r}; choose from {', '.join(DTYPES)}")
    return DTYPES[name]


class ComputeCopy:
    """A low-precision copy of ``master`` that shares nothing with it.

    Args:
        master: the fp32 module the optimizer updates.
        dtype: compute dtype of the copy (floating parameters are cast; integer buffers kept).

    Attributes:
        module: the copy (same class, same parameter names and order as ``master``).
    """

    def __init__(self, master: nn.Module, dtype: torch.dtype) -> None:
        self.master = master
        self.dtype = dtype
        self.module = copy.deepcopy(master)
        for p in self.module.parameters():
            p.data = p.data.to(dtype)
        self._pairs = list(zip(master.parameters(), self.module.parameters(), strict=True))

    @torch.no_grad()
    def pull(self) -> None:
        """Copy (and cast) the master's current parameters into the copy."""
        for p_master, p_copy in self._pairs:
            p_copy.copy_(p_master)

    @torch.no_grad()
    def push_grads(self) -> None:
        """Set each master parameter's ``.grad`` to the copy's gradient in the master's dtype (None stays None)."""
        for p_master, p_copy in self._pairs:
            p_master.grad = None if p_copy.grad is None else p_copy.grad.to(p_master.dtype)

    def zero_grad(self) -> None:
        """Drop the copy's gradients."""
        for _, p_copy in self._pairs:
            p_copy.grad = None

    def cast(self, x: Tensor | None) -> Tensor | None:
        """A floating input tensor in the compute dtype (None passes through)."""
        return None if x is None else x.to(self.dtype)
