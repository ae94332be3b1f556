"""Predictor: a frozen BiView-Touch checkpoint -> per-window predictions (no ROS).

Input windows are raw glove readings in the layout's canonical taxel order: ``left`` and
``right`` of shape (T, C) float32 (or (N, T, C) for :meth:`Predictor.predict_batch`). The model
normalizes them with the input statistics stored in the checkpoint.

The forward pass is one :class:`~biview_touch_ros.serving.frozen.FrozenBiView` run by an inference runtime
(:mod:`biview_touch_ros.serving.runtimes`: ``torch``, ``torch-compile``, ``openvino`` or ``auto``), chosen in
:meth:`Predictor.from_checkpoint` and checked there against eager fp32 on the checkpoint's
reference window (:mod:`biview_touch_ros.serving.reference`); :meth:`Predictor.from_export` loads a
directory written by ``biview-touch export`` (OpenVINO, no checkpoint needed). Input validation
(:meth:`Predictor.check_windows`) runs before the runtime.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from biview_touch_ros.core.layout import HandLayout
from biview_touch_ros.core.resources import model_path
from biview_touch_ros.core.vocab import PHASE_CLASSES, WRIST_CLASSES
from biview_touch_ros.serving.checkpoint import Checkpoint, load_checkpoint
from biview_touch_ros.serving.export_format import SIDECAR, load_export
from biview_touch_ros.serving.frozen import OUTPUT_NAMES, FrozenBiView
from biview_touch_ros.serving.frozen_checkpoint import checkpoint_reference, frozen_from_checkpoint
from biview_touch_ros.serving.reference import Reference
from biview_touch_ros.serving.runtime_settings import RuntimeSettings
from biview_touch_ros.serving.runtimes import Runtime, RuntimeCheck, Selection, TorchRuntime, prepare_runtime

log = logging.getLogger("biview_touch.inference")

DEFAULT_CHECKPOINT = "biview_small.pt"
HANDS = ("left", "right")
_DTYPES = {"float32": torch.float32, "fp32": torch.float32, "bfloat16": torch.bfloat16, "bf16": torch.bfloat16}


class InputError(ValueError):
    """A window handed to the Predictor has the wrong shape, dtype or non-finite values."""


def resolve_dtype(dtype: str | torch.dtype) -> torch.dtype:
    """``"float32" | "bfloat16"`` (or a torch dtype) -> torch dtype, with a clear error otherwise."""
    if isinstance(dtype, torch.dtype):
        if dtype in (torch.float32, torch.bfloat16):
            return dtype
    elif str(dtype).lower() in _DTYPES:
        return _DTYPES[str(dtype).lower()]
    raise ValueError(f"unsupported dtype {dtype!r}: expected 'float32' or 'bfloat16'")


def prediction_names(horizons_ms: Sequence[int]) -> list[str]:
    """The fixed order of named values a :class:`Prediction` flattens to (used by ``~/prediction``).

    Per hand (left, then right): ``<hand>/phase/<class>`` for the 6 phase classes in
    PHASE_CLASSES order, ``<hand>/contact``, ``<hand>/transition/<h>ms`` per horizon,
    ``<hand>/force`` (newtons, a regression value, not a probability); then
    ``wrist/<class>`` for the 4 wrist-motion classes.
    """
    names: list[str] = []
    for hand in HANDS:
        names += [f"{hand}/phase/{c}" for c in PHASE_CLASSES]
        names.append(f"{hand}/contact")
        names += [f"{hand}/transition/{int(h)}ms" for h in horizons_ms]
        names.append(f"{hand}/force")
    names += [f"wrist/{c}" for c in WRIST_CLASSES]
    return names


@dataclass(frozen=True)
class HandPrediction:
    """One hand's outputs: ``phase_probs`` (6,), ``contact_prob``, ``transition_probs`` (H,), ``force`` (N)."""

    phase_probs: np.ndarray
    contact_prob: float
    transition_probs: np.ndarray
    force: float

    @property
    def phase(self) -> str:
        """Most probable phase class name."""
        return PHASE_CLASSES[int(np.argmax(self.phase_probs))]


@dataclass(frozen=True)
class Prediction:
    """Predictions for one bimanual window."""

    left: HandPrediction
    right: HandPrediction
    wrist_motion_probs: np.ndarray
    horizons_ms: tuple[int, ...]

    @property
    def wrist_motion(self) -> str:
        """Most probable wrist-motion class name."""
        return WRIST_CLASSES[int(np.argmax(self.wrist_motion_probs))]

    def values(self) -> np.ndarray:
        """Flat float64 vector in :func:`prediction_names` order."""
        out: list[float] = []
        for h in (self.left, self.right):
            out += [*h.phase_probs.tolist(), h.contact_prob, *h.transition_probs.tolist(), h.force]
        out += self.wrist_motion_probs.tolist()
        return np.asarray(out, dtype=np.float64)

    def named_values(self) -> list[tuple[str, float]]:
        """``[(name, value), ...]`` in :func:`prediction_names` order."""
        return list(zip(prediction_names(self.horizons_ms), self.values().tolist(), strict=True))


@dataclass(frozen=True)
class BatchPrediction:
    """Predictions for N windows: ``phase_probs`` (N,2,6), ``contact_prob`` (N,2),
    ``transition_probs`` (N,2,H), ``force`` (N,2), ``wrist_motion_probs`` (N,4); hand axis = (left, right)."""

    phase_probs: np.ndarray
    contact_prob: np.ndarray
    transition_probs: np.ndarray
    force: np.ndarray
    wrist_motion_probs: np.ndarray
    horizons_ms: tuple[int, ...]

    def __len__(self) -> int:
        return int(self.phase_probs.shape[0])

    def __getitem__(self, i: int) -> Prediction:
        hands = [
            HandPrediction(
                phase_probs=self.phase_probs[i, h].copy(),
                contact_prob=float(self.contact_prob[i, h]),
                transition_probs=self.transition_probs[i, h].copy(),
                force=float(self.force[i, h]),
            )
            for h in range(2)
        ]
        return Prediction(hands[0], hands[1], self.wrist_motion_probs[i].copy(), self.horizons_ms)


class Predictor:
    """Frozen backbone + readout heads behind one inference runtime; thread-compatible (one call at a
    time per instance).

    Attributes:
        frame_rate_hz: the frame rate (Hz) the model was trained at (the checkpoint's recorded
            rate; the model config's ``heads.rate_hz`` for older checkpoints or when built directly):
            the paired input rate the windows should have (:func:`biview_touch_ros.stream.pipeline.rate_mismatch`).
        runtime: the :class:`~biview_touch_ros.serving.runtimes.Runtime` running the forward pass.
        runtime_check: its :class:`~biview_touch_ros.serving.runtimes.RuntimeCheck` against eager fp32 on the
            reference window (max abs difference per output); None when built directly.
        selection: how the runtime was chosen (``auto``: every candidate); None when built directly.
        reference: the reference window it was checked on; None when built directly.
        model, heads: the torch modules (None for an exported model, :meth:`from_export`).
    """

    def __init__(
        self,
        model: torch.nn.Module,
        heads: torch.nn.Module,
        layout: HandLayout,
        device: str | torch.device = "cpu",
        dtype: str | torch.dtype = "float32",
        model_id: str = "",
        frame_rate_hz: float | None = None,
        *,
        runtime: Runtime | None = None,
        selection: Selection | None = None,
        reference: Reference | None = None,
    ) -> None:
        """Eager torch (``dtype`` float32 or bfloat16 autocast) unless ``runtime`` is given (then
        ``dtype`` is the runtime's); see :meth:`from_checkpoint` for the other runtimes."""
        device = torch.device(device)
        self.model = model.to(device).eval()
        self.heads = heads.to(device).eval()
        if runtime is None:
            frozen = FrozenBiView(self.model, self.heads)
            runtime = TorchRuntime(frozen, str(resolve_dtype(dtype)).removeprefix("torch."), device)
        self._setup(layout, model.cfg, runtime, model_id, frame_rate_hz, selection, reference)

    def _setup(self, layout: HandLayout, cfg: Any, runtime: Runtime, model_id: str, frame_rate_hz: float | None,
               selection: Selection | None, reference: Reference | None) -> None:
        self.layout = layout
        self.cfg = cfg
        self.runtime = runtime
        self.device = runtime.device
        self.dtype = resolve_dtype(runtime.dtype)
        self.selection = selection
        self.runtime_check: RuntimeCheck | None = None if selection is None else selection.check
        self.requested_runtime = runtime.name if selection is None else selection.requested
        self.reference = reference
        self.window = int(cfg.window)
        self.num_taxels = layout.num_taxels
        self.horizons_ms = tuple(int(h) for h in cfg.heads.horizons_ms)
        self.frame_rate_hz = float(cfg.heads.rate_hz if frame_rate_hz is None else frame_rate_hz)
        if not (np.isfinite(self.frame_rate_hz) and self.frame_rate_hz > 0):
            raise ValueError(f"frame_rate_hz must be a finite number of Hz > 0, got {frame_rate_hz!r}")
        self.model_id = model_id or f"{cfg.name}:{layout.fingerprint()}"

    @property
    def runtime_name(self) -> str:
        """The runtime running the forward pass: ``torch`` | ``torch-compile`` | ``openvino``."""
        return self.runtime.name

    @property
    def max_abs_diff(self) -> dict[str, float]:
        """Per output, the max abs difference from eager fp32 on the reference window ({} if unchecked)."""
        return {} if self.runtime_check is None else dict(self.runtime_check.max_abs_diff)

    def runtime_summary(self) -> str:
        """One line: runtime, dtype, how it was chosen, its check."""
        if self.selection is None:
            return f"{self.runtime.describe()} (not checked)"
        return self.selection.summary()

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_checkpoint(
        cls,
        path: str | os.PathLike | None = None,
        device: str | torch.device = "cpu",
        dtype: str | torch.dtype = "float32",
        layout: HandLayout | None = None,
        *,
        runtime: str = "torch",
        cache_dir: str | os.PathLike | None = None,
        threads: int | None = None,
        settings: RuntimeSettings | str | os.PathLike | None = None,
    ) -> Predictor:
        """Load a checkpoint (default: the shipped ``models/biview_small.pt``) onto an inference runtime.

        A directory written by ``biview-touch export`` is loaded by :meth:`from_export` (``device`` and
        ``cache_dir`` do not apply to it).

        Args:
            dtype: ``float32`` | ``bfloat16`` | ``auto`` (bf16 where the runtime and CPU compute it
                natively; for ``runtime="auto"``, each candidate's own dtype).
            runtime: ``torch`` (eager, the default) | ``torch-compile`` | ``openvino`` | ``auto`` (the
                fastest that passes the check; candidates and tolerances in ``config/runtimes.yaml``).
            cache_dir: where conversions / compilations are cached (None: ``$BIVIEW_TOUCH_CACHE_DIR``,
                ``runtimes.yaml``, ``~/.cache/biview_touch_ros``).
            threads: OpenVINO's inference threads (None: torch's current count); for the torch
                runtimes a value sets torch's process-wide intra-op threads.
            settings: ``config/runtimes.yaml`` or another file / loaded settings.

        Raises:
            CheckpointError: a missing, truncated, foreign or mismatched file (or export directory).
            RuntimeCheckError: the runtime's outputs differ from eager fp32 on the reference window
                beyond its tolerance (never a silent fallback). RuntimeBuildError: it cannot run here.
        """
        p = model_path(DEFAULT_CHECKPOINT) if path is None or str(path) == "" else Path(path)
        if p.is_dir():
            if (p / SIDECAR).is_file():
                return cls.from_export(p, dtype=dtype, layout=layout, runtime=runtime, threads=threads,
                                       settings=settings)
        ckpt: Checkpoint = load_checkpoint(p)
        lay = layout or HandLayout.default()
        frozen = frozen_from_checkpoint(ckpt, lay)
        reference = checkpoint_reference(ckpt, frozen)
        sel = prepare_runtime(runtime, frozen.to(device), reference, dtype=dtype, device=device, threads=threads,
                              cache_dir=cache_dir, settings=settings)
        return cls(frozen.model, frozen.heads, lay, device=device, dtype=sel.runtime.dtype, model_id=ckpt.model_id,
                   frame_rate_hz=ckpt.frame_rate_hz, runtime=sel.runtime, selection=sel, reference=reference)

    @classmethod
    def from_export(
        cls,
        path: str | os.PathLike,
        dtype: str | torch.dtype = "auto",
        layout: HandLayout | None = None,
        *,
        runtime: str = "openvino",
        threads: int | None = None,
        settings: RuntimeSettings | str | os.PathLike | None = None,
    ) -> Predictor:
        """Load a directory written by ``biview-touch export`` (OpenVINO IR or ONNX) on the openvino runtime.

        The sidecar's layout fingerprint must match ``layout`` (default: the shipped one), as for a
        checkpoint; the model is checked against the reference outputs stored next to it.

        Raises:
            CheckpointError: (``ExportError``) a bad directory, sidecar or layout; RuntimeCheckError:
                the model disagrees with its reference outputs beyond the tolerance.
        """
        lay = layout or HandLayout.default()
        exported = load_export(path, lay)
        sel = exported.prepare(dtype=dtype, runtime=runtime, threads=threads, settings=settings)
        obj = cls.__new__(cls)
        obj.model = obj.heads = None
        obj._setup(lay, exported.config, sel.runtime, exported.model_id, exported.frame_rate_hz, sel,
                   exported.reference)
        return obj

    # ------------------------------------------------------------------ validation
    def check_windows(self, x: np.ndarray | torch.Tensor, name: str, batched: bool) -> torch.Tensor:
        """Validate a (T,C) or (N,T,C) window and return it as a float32 tensor on the device."""
        want = f"(N, {self.window}, {self.num_taxels})" if batched else f"({self.window}, {self.num_taxels})"
        if not isinstance(x, (np.ndarray, torch.Tensor)):
            raise InputError(f"{name}: expected a numpy array of shape {want}, got {type(x).__name__}")
        if isinstance(x, np.ndarray) and not x.flags.writeable:
            x = np.array(x)  # memmapped / read-only windows: torch cannot alias them safely
        t = torch.as_tensor(x)
        if not t.is_floating_point():
            raise InputError(f"{name}: expected float32 values, got dtype {t.dtype}")
        nd = 3 if batched else 2
        if t.dim() != nd or tuple(t.shape[-2:]) != (self.window, self.num_taxels) or (batched and t.shape[0] == 0):
            raise InputError(f"{name}: window has shape {tuple(t.shape)}, expected {want} (frames x taxels)")
        t = t.to(device=self.device, dtype=torch.float32)
        finite = torch.isfinite(t)
        if not bool(finite.all()):
            bad = (~finite).nonzero()[0].tolist()
            raise InputError(
                f"{name}: {int((~finite).sum())} non-finite value(s) (NaN/inf), first at index {tuple(bad)};"
                " expected finite readings"
            )
        return t

    # ------------------------------------------------------------------ inference
    @torch.inference_mode()
    def _forward(self, left: torch.Tensor, right: torch.Tensor) -> dict[str, torch.Tensor]:
        """Validated (B, T, C) windows -> ``{output name: (B, ...) float32}`` through the runtime."""
        return dict(zip(OUTPUT_NAMES, self.runtime(left, right), strict=True))

    def predict(self, left: np.ndarray, right: np.ndarray) -> Prediction:
        """One bimanual window: ``left``, ``right`` (T, C) float32 raw readings -> :class:`Prediction`."""
        lt = self.check_windows(left, "left", batched=False)[None]
        rt = self.check_windows(right, "right", batched=False)[None]
        return self._to_batch(self._forward(lt, rt))[0]

    def predict_batch(self, left: np.ndarray, right: np.ndarray, batch_size: int = 64) -> BatchPrediction:
        """Many windows: ``left``, ``right`` (N, T, C) -> :class:`BatchPrediction` (processed in chunks)."""
        lt = self.check_windows(left, "left", batched=True)
        rt = self.check_windows(right, "right", batched=True)
        if lt.shape[0] != rt.shape[0]:
            raise InputError(f"left has {lt.shape[0]} windows but right has {rt.shape[0]}; expected equal counts")
        if batch_size <= 0:
            raise ValueError(f"batch_size must be positive, got {batch_size}")
        chunks = [self._forward(lt[i:i + batch_size], rt[i:i + batch_size]) for i in range(0, lt.shape[0], batch_size)]
        merged = {k: torch.cat([c[k] for c in chunks]) for k in chunks[0]}
        return self._to_batch(merged)

    def warmup(self, iterations: int = 2) -> None:
        """Run a few forwards on zeros so the first real inference is not the slow one."""
        shape = (1, self.window, self.num_taxels)
        left, right = torch.zeros(shape, device=self.device), torch.zeros(shape, device=self.device)
        for _ in range(max(0, iterations)):
            self._forward(left, right)

    def _to_batch(self, out: dict[str, torch.Tensor]) -> BatchPrediction:
        return BatchPrediction(
            phase_probs=out["phase"].cpu().numpy(),
            contact_prob=out["contact"].cpu().numpy(),
            transition_probs=out["transition"].cpu().numpy(),
            force=out["force"].cpu().numpy(),
            wrist_motion_probs=out["wrist"].cpu().numpy(),
            horizons_ms=self.horizons_ms,
        )
