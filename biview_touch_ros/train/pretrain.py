"""Self-supervised BiView-Touch pretraining from a window cache (``biview-touch pretrain``).

Objective (seed §Method): functional masking (one primary group + distractors, p from
``config/objective.yaml``), both directions alternating with shared parameters, EMA-teacher targets,
counterfactual Delta (time-shifted within-session source) and pi (source-region derangement)
branches, L = L_comp + lambda_sync L_sync + lambda_layout L_layout; AdamW (lr 2e-4, wd 0.05 on
weight matrices) with linear warm-up + cosine decay; cosine EMA momentum 0.996 -> 1.0.

Run directory (``--out RUN``):

* ``train_state.pt``: resumable state (model, EMA teacher, AdamW moments, step, settings); loaded
  with ``weights_only=True``. ``--resume`` continues from it bit-for-bit: the learning rate and the
  EMA momentum are pure functions of the step, and every random draw of step s (data order,
  directions, masks, Delta sources, permutations) is seeded from (seed, s) for the whole global
  batch and sliced by rank (dropout: from (seed, s, rank)), so there is no generator state that
  could drift, and a DDP run draws what the single-process run with the same global batch draws.
* ``checkpoint.pt``: the backbone for probing (``model.checkpoint`` format, no heads).
* ``metrics.jsonl``: one line per ``log_every`` steps (loss terms, ranking gaps, lr, momentum,
  ``teacher_init_fraction`` = the product of the EMA momenta so far, collapse diagnostics,
  windows/s) plus events: ``schedule`` (run length, the teacher's init weight at the end of the
  schedule; a ``schedule_warning`` when that exceeds :data:`TEACHER_INIT_LIMIT`),
  ``online_probe`` (``train/online_probe.py``, against a random-init control), ``collapse_warning``
  and ``stop`` (plateau / wall-time budget); ``loss_curve.png``, ``convergence.png``; ``run.json``.
* ``snapshots/step_NNNNNN.pt``: the backbone every ``snapshot_every`` steps.

Delta sources (``delta_source``, ``train/batches.py``): ``independent`` (default) draws each
window's time-shifted source on its own and encodes it separately (3B encoder windows per step);
``batch_partner`` visits the split as same-session pairs >= ``delta_min_shift_frames`` apart and
uses each partner's + source as the other's Delta source (2B encoder windows; the same constraint,
drawn jointly with the batch; unpaired windows get an independent, separately encoded one and are
logged as ``delta_unpaired``).

Run length: ``steps`` or ``epochs`` of the split (the LR and EMA cosines span it). Precision:
``dtype: bfloat16`` computes forward and backward on bf16 copies of the student and the teacher
(``auto``: bfloat16 only where the CPU has native bf16, else float32; the resolved dtype is recorded),
with the optimizer, clipping and EMA on fp32 masters (``train/precision.py``).

Multi-process: ``torchrun --nproc-per-node N -m biview_touch_ros.cli pretrain ...`` (or the
``biview-touch`` script under torchrun) uses DistributedDataParallel over the step module; the global
batch is split over ranks and rank 0 writes every file.
"""

from __future__ import annotations

import logging
import math
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from biview_touch_ros.core.layout import HandLayout
from biview_touch_ros.core.schema import ConfigError
from biview_touch_ros.model.biview import BiViewTouch
from biview_touch_ros.model.config import ModelConfig
from biview_touch_ros.model.losses import ObjectiveConfig, collapse_stats
from biview_touch_ros.model.masking import FunctionalMask, sample_functional_mask
from biview_touch_ros.model.teacher import EMATeacher
from biview_touch_ros.serving.checkpoint import save_checkpoint
from biview_touch_ros.train import distributed as dist_glue
from biview_touch_ros.train.batches import (
    STREAM_MASK,
    STREAM_PERM,
    STREAM_TORCH,
    WindowPairSampler,
    gather_windows,
    step_seed,
)
from biview_touch_ros.train.cachedata import CacheView, open_cache
from biview_touch_ros.train.config import TrainConfig
from biview_touch_ros.train.online_probe import OnlineProbe, probe_indices
from biview_touch_ros.train.plots import plot_convergence, plot_loss_curve
from biview_touch_ros.train.precision import AUTO, ComputeCopy, choose_dtype, resolve_dtype
from biview_touch_ros.train.runlog import MetricsLog, provenance, read_jsonl, write_json
from biview_touch_ros.train.step import PretrainStep, random_derangements

log = logging.getLogger("biview_touch.pretrain")

STATE_FILE = "train_state.pt"
CHECKPOINT_FILE = "checkpoint.pt"
METRICS_FILE = "metrics.jsonl"
STATE_FORMAT = "biview_touch_train_state"
#: the entries of :meth:`Pretrainer.run_identity`: what a resume must find unchanged
IDENTITY_KEYS = ("train_config", "model_config", "objective", "layout_fingerprint", "cache")
TEACHER_INIT_LIMIT = 0.01  # a run whose EMA keeps more of the teacher's random init than this is "too short"


class PretrainError(RuntimeError):
    """Pretraining cannot start or resume (bad cache, mismatched state file, ...)."""


def _identity_difference(saved: Any, now: Any) -> str:
    """What differs between a saved and the current identity entry, key by key where both are mappings."""
    if not (isinstance(saved, dict) and isinstance(now, dict)):
        return f"saved {saved!r}, now {now!r}"
    keys = [k for k in sorted(set(saved) | set(now)) if saved.get(k) != now.get(k)]
    text = "; ".join(f"{k}: saved {saved.get(k)!r}, now {now.get(k)!r}" for k in keys)
    if "dtype" in keys:
        text += f" (dtype {AUTO!r} picks per CPU: pass --dtype {saved.get('dtype')} to continue this run)"
    return text


# ---------------------------------------------------------------------------------------- pieces
def lr_at(step: int, cfg: TrainConfig, total_steps: int) -> float:
    """Learning rate of optimizer step ``step`` (0-based) of a ``total_steps`` run: linear warm-up, then
    cosine to min_lr_ratio * lr."""
    if step < cfg.warmup_steps:
        return cfg.lr * (step + 1) / (cfg.warmup_steps + 1)
    span = max(1, total_steps - cfg.warmup_steps - 1)
    t = min(1.0, (step - cfg.warmup_steps) / span)
    floor = cfg.lr * cfg.min_lr_ratio
    return floor + (cfg.lr - floor) * 0.5 * (1.0 + math.cos(math.pi * t))


def momentum_log_prefix(teacher: EMATeacher, updates: int) -> np.ndarray:
    """(updates + 1,) cumulative sums of log m(s) for s < updates (entry n: log of the product after n updates)."""
    logs = [math.log(max(teacher.momentum(s), 1e-300)) for s in range(int(updates))]
    return np.concatenate([[0.0], np.cumsum(logs)])


def momentum_product(teacher: EMATeacher, updates: int) -> float:
    """prod_{s=0}^{updates-1} m(s): the weight the EMA teacher still gives its step-0 (random) weights
    after ``updates`` updates with its cosine schedule (exact: the same m(s) the updates use)."""
    return float(math.exp(momentum_log_prefix(teacher, updates)[-1]))


def input_stats(view: CacheView, index: np.ndarray, n: int, seed: int, floor_ratio: float) -> tuple[np.ndarray,
                                                                                                    np.ndarray]:
    """Per-taxel mean / std over both hands of ``n`` training windows drawn with ``seed``.

    The layout's taxel order is shared by both hands (mirrored canonical order), so one (C,) pair
    serves both. A taxel's std is floored at ``floor_ratio`` x the median taxel std (dead taxels).

    Returns:
        (mean (C,), std (C,)) float32.
    """
    pick = np.sort(np.random.default_rng(seed).choice(index, size=min(n, index.size), replace=False))
    acc = np.zeros(view.num_taxels, dtype=np.float64)
    acc2 = np.zeros(view.num_taxels, dtype=np.float64)
    count = 0
    for chunk in np.array_split(pick, max(1, pick.size // 64)):
        for arr in (view.left, view.right):
            x = gather_windows(arr, chunk).astype(np.float64).reshape(-1, view.num_taxels)
            acc += x.sum(axis=0)
            acc2 += (x * x).sum(axis=0)
            count += x.shape[0]
    mean = acc / count
    std = np.sqrt(np.maximum(acc2 / count - mean * mean, 0.0))
    floor = max(float(np.median(std)) * floor_ratio, 1e-6)
    return mean.astype(np.float32), np.maximum(std, floor).astype(np.float32)


def build_optimizer(model: nn.Module, cfg: TrainConfig) -> torch.optim.AdamW:
    """AdamW with weight decay on >= 2-D weight matrices only (biases, norms, 1-D embeddings/tokens: 0)."""
    decay, no_decay = [], []
    for name, p in model.named_parameters():
        if not p.requires_grad:
            continue
        (decay if p.dim() >= 2 and not name.endswith("mask_token") else no_decay).append(p)
    return torch.optim.AdamW(
        [{"params": decay, "weight_decay": cfg.weight_decay}, {"params": no_decay, "weight_decay": 0.0}],
        lr=cfg.lr, betas=cfg.betas,
    )


@dataclass
class PretrainResult:
    """What a run (or a resumed part of it) did."""

    run_dir: Path
    start_step: int
    end_step: int
    total_steps: int
    seconds: float
    windows_per_s: float
    final: dict[str, float]
    collapse_warnings: int
    stop_reason: str = "finished"

    @property
    def finished(self) -> bool:
        """True once every configured step has run."""
        return self.end_step >= self.total_steps


# ---------------------------------------------------------------------------------------- trainer
class Pretrainer:
    """Holds model, EMA teacher, optimizer and sampler; :meth:`run` trains and writes the run dir.

    Args:
        cache: window-cache directory (``biview-touch windows`` output).
        run_dir: output directory.
        cfg: training settings.
        layout: hand layout (default: the shipped one); must match the cache.
        resume: continue from ``run_dir/train_state.pt`` (error if missing or incompatible).
        ctx: distributed context (default: from the torchrun environment).
        progress: show a tqdm progress bar on rank 0.
        compile: run the student step and the teacher through ``torch.compile`` (``--compile``;
            ``bench --train`` measures it; off by default: minutes of compilation per process).
    """

    def __init__(self, cache: str | Path, run_dir: str | Path, cfg: TrainConfig, layout: HandLayout | None = None,
                 resume: bool = False, ctx: dist_glue.DistContext | None = None, progress: bool = True,
                 compile: bool = False) -> None:
        # the settings' dtype as this run computes it (auto: per this CPU), recorded in the run's identity
        cfg = cfg.replace(dtype=choose_dtype(cfg.dtype))
        self.cfg = cfg
        self.ctx = ctx or dist_glue.init_distributed("cpu")
        self.layout = layout or HandLayout.default()
        self.run_dir = Path(run_dir)
        self.progress = progress
        self.view = open_cache(cache, self.layout)
        self.train_index = self.view.split_indices(cfg.split)
        if self.train_index.size < 2:
            raise PretrainError(
                f"{cache}: split {cfg.split!r} has {self.train_index.size} window(s); pretraining needs at least 2"
                f" (splits in this cache: {self.view.split_sizes()})"
            )
        self.objective = ObjectiveConfig.load(cfg.objective)
        base = ModelConfig.load(cfg.model)
        if base.window != self.view.window:
            raise PretrainError(f"model config {base.name!r} expects T={base.window} frames but the cache windows"
                                f" have T={self.view.window}")
        self.model_cfg = base.replace(decoder=cfg.decoder)
        # the rate of the windows trained on, recorded in every checkpoint (the node and replay compare
        # their paired input rate against it); a cache without one: the model config's heads.rate_hz
        cache_rate = self.view.meta.get("rate_hz")
        self.frame_rate_hz = float(cache_rate) if cache_rate else float(self.model_cfg.heads.rate_hz)
        try:
            self.total_steps = cfg.total_steps(int(self.train_index.size))
        except ConfigError as exc:
            raise PretrainError(str(exc)) from exc
        self._build_networks(compile)
        self.optimizer = build_optimizer(self.model, cfg)
        try:
            self.sampler = WindowPairSampler(self.train_index, self.view.session_code, self.view.frame_end,
                                             cfg.batch_size, cfg.seed, cfg.delta_min_shift_frames,
                                             self.ctx.rank, self.ctx.world_size, delta_source=cfg.delta_source)
        except ValueError as exc:
            raise PretrainError(str(exc)) from exc
        self.compiled = bool(compile)
        self.step = 0
        self.probe_history: list[dict[str, Any]] = []
        if resume:
            self._load_state()
        self._init_online_probe(cache)

    def _build_networks(self, compile: bool) -> None:
        """Student (seeded, with the split's input statistics), EMA teacher, compute copies and the step module."""
        cfg = self.cfg
        torch.manual_seed(cfg.seed)
        self.model = BiViewTouch(self.model_cfg, self.layout).to(self.ctx.device)
        mean, std = input_stats(self.view, self.train_index, cfg.stats_windows, cfg.seed, cfg.std_floor_ratio)
        self.model.set_input_stats(torch.from_numpy(mean), torch.from_numpy(std))
        self.teacher = EMATeacher(self.model.encoder, self.model_cfg.d_e, self.model_cfg.d_d,
                                  self.objective.momentum_start, self.objective.momentum_end,
                                  total_steps=self.total_steps, projection_seed=self.objective.projection_seed)
        self.teacher.to(self.ctx.device)
        # bf16: forward / backward on compute copies, optimizer and EMA on the fp32 masters
        self.compute_dtype = resolve_dtype(cfg.dtype)
        self.student_copy = self.teacher_copy = None
        compute_model, self.teacher_fn = self.model, self.teacher.targets
        if self.compute_dtype != torch.float32:
            self.student_copy = ComputeCopy(self.model, self.compute_dtype)
            self.teacher_copy = ComputeCopy(self.teacher, self.compute_dtype)
            compute_model, self.teacher_fn = self.student_copy.module, self.teacher_copy.module.targets
        self.step_module = PretrainStep(compute_model, self.objective, cfg.uses_sync, cfg.uses_layout)
        self.ddp = dist_glue.wrap_ddp(self.step_module, self.ctx, find_unused_parameters=False)
        if compile:
            self.ddp = torch.compile(self.ddp)
            self.teacher_fn = torch.compile(self.teacher_fn)

    def _init_online_probe(self, cache: str | Path) -> None:
        """Online probe and its random-init control scores (rank 0, when ``probe_every`` is set)."""
        cfg = self.cfg
        self.online_probe = self.random_init_scores = None
        if cfg.probe_every and self.ctx.is_main:
            try:
                self.online_probe = OnlineProbe(self.view, probe_indices(self.view, cfg.probe_split, cfg.probe_windows))
            except ValueError as exc:
                raise PretrainError(f"{cache}: {exc}") from exc
            control = BiViewTouch(self.model_cfg, self.layout).to(self.ctx.device)  # fresh weights, same stats
            control.load_state_dict({k: v for k, v in self.model.state_dict().items()
                                     if k in ("input_mean", "input_std")}, strict=False)
            self.random_init_scores = self.online_probe.score(control)

    # ------------------------------------------------------------------ state
    def run_identity(self, *keys: str) -> dict[str, Any]:
        """The run's identity: its settings, the layout and the data (plain values).

        Saved in the training state and checked on resume (all of :data:`IDENTITY_KEYS`), and
        recorded in ``run.json`` and in every checkpoint's provenance (``keys``: only these, in order).
        """
        identity = {
            "train_config": self.cfg.to_dict(),
            "model_config": self.model_cfg.to_dict(),
            "objective": self.objective.to_dict(),
            "layout_fingerprint": self.layout.fingerprint(),
            "cache": self.view.identity(),
        }
        return {k: identity[k] for k in (keys or IDENTITY_KEYS)}

    def _backbone_provenance(self, kind: str, **extra: Any) -> dict[str, Any]:
        """Provenance of a saved backbone (checkpoint or snapshot) at this step."""
        return provenance(kind=kind, variant=self.cfg.variant, step=self.step, total_steps=self.total_steps,
                          epochs_seen=round(self.sampler.epoch_of(self.step), 4), **extra,
                          **self.run_identity("train_config", "objective", "cache"))

    def state_dict(self) -> dict[str, Any]:
        """Everything needed to continue bit-for-bit (plain tensors and primitives only)."""
        return {
            "format": STATE_FORMAT,
            "step": self.step,
            "total_steps": self.total_steps,
            "probe_history": self.probe_history,
            **self.run_identity(),
            "world_size": self.ctx.world_size,
            "model": self.model.state_dict(),
            "teacher": self.teacher.state_dict(),
            "optimizer": self.optimizer.state_dict(),
        }

    def _load_state(self) -> None:
        path = self.run_dir / STATE_FILE
        if not path.is_file():
            raise PretrainError(f"--resume: no training state at {path} (start without --resume)")
        try:
            st = torch.load(path, map_location=self.ctx.device, weights_only=True)
        except Exception as exc:  # noqa: BLE001 - any unreadable file gets the same clear error
            raise PretrainError(f"--resume: {path} is not a readable training state: {exc}") from exc
        if not isinstance(st, dict) or st.get("format") != STATE_FORMAT:
            raise PretrainError(f"--resume: {path} is not a BiView-Touch training state")
        for key, want in self.run_identity().items():
            saved = st.get(key)
            if key == "train_config" and isinstance(saved, dict):  # states from before the key existed
                saved = {"delta_source": "independent", **saved}
            if saved != want:
                raise PretrainError(f"--resume: {path} was written with a different {key.replace('_', ' ')}:"
                                    f" {_identity_difference(saved, want)}; resume needs identical settings and data")
        if st.get("world_size") != self.ctx.world_size:
            log.warning("resuming a %s-process run with %s processes: batches are identical, floating-point "
                        "reduction order is not", st.get("world_size"), self.ctx.world_size)
        self.model.load_state_dict(st["model"])
        self.teacher.load_state_dict(st["teacher"])
        self.optimizer.load_state_dict(st["optimizer"])
        self.step = int(st["step"])
        self.probe_history = list(st.get("probe_history", []))

    def save(self) -> None:
        """Write ``train_state.pt`` and ``checkpoint.pt`` atomically (rank 0 only)."""
        if not self.ctx.is_main:
            return
        self.run_dir.mkdir(parents=True, exist_ok=True)
        tmp = self.run_dir / (STATE_FILE + ".tmp")
        torch.save(self.state_dict(), tmp)
        tmp.replace(self.run_dir / STATE_FILE)
        prov = self._backbone_provenance("pretrained backbone", teacher_init_fraction=self.teacher_init_fraction())
        save_checkpoint(self.run_dir / CHECKPOINT_FILE, self.model, self.layout, provenance=prov,
                        frame_rate_hz=self.frame_rate_hz)

    def save_snapshot(self) -> Path | None:
        """Keep a copy of the backbone at this step as ``RUN/snapshots/step_NNNNNN.pt`` (rank 0)."""
        if not self.ctx.is_main:
            return None
        path = self.run_dir / "snapshots" / f"step_{self.step:06d}.pt"
        path.parent.mkdir(parents=True, exist_ok=True)
        return save_checkpoint(path, self.model, self.layout,
                               provenance=self._backbone_provenance("pretrained backbone snapshot"),
                               frame_rate_hz=self.frame_rate_hz)

    # ------------------------------------------------------------------ schedule accounting
    def teacher_init_fraction(self, upto: int | None = None) -> float:
        """Weight of the teacher's random initialisation after ``upto`` EMA updates (default: so far).

        The EMA keeps prod_{s < upto} m(s) of its step-0 weights (each update multiplies them by m);
        see :func:`momentum_product`.
        """
        if not hasattr(self, "_log_m_cum"):  # the schedule is fixed: one table for the whole run
            self._log_m_cum = momentum_log_prefix(self.teacher, self.total_steps)
        n = min(max(int(self.step if upto is None else upto), 0), self.total_steps)
        return float(math.exp(self._log_m_cum[n]))

    # ------------------------------------------------------------------ one step
    def _tensors(self, batch) -> dict[str, torch.Tensor]:
        dev = self.ctx.device
        left = torch.from_numpy(gather_windows(self.view.left, batch.index)).to(dev)
        right = torch.from_numpy(gather_windows(self.view.right, batch.index)).to(dev)
        hand = torch.from_numpy(batch.hand_t).to(dev)
        is_left = (hand == 0)[:, None, None]
        target = torch.where(is_left, left, right)
        source = torch.where(is_left, right, left)
        out = {"target": self.model.normalize(target), "source": self.model.normalize(source), "hand": hand}
        if not self.step_module.use_sync:
            return out
        if batch.partner is None:
            sl = torch.from_numpy(gather_windows(self.view.left, batch.shifted)).to(dev)
            sr = torch.from_numpy(gather_windows(self.view.right, batch.shifted)).to(dev)
            out["shifted"] = self.model.normalize(torch.where(is_left, sr, sl))
            return out
        # batch_partner: a paired sample's Delta source is its partner's + source (row partner[b]);
        # an unpaired one's is encoded as an extra source row B + i
        alone = np.nonzero(batch.partner < 0)[0]
        B = batch.index.size
        delta_index = batch.partner.copy()
        delta_index[alone] = B + np.arange(alone.size)
        if alone.size:
            ex = batch.shifted[alone]
            sl = torch.from_numpy(gather_windows(self.view.left, ex)).to(dev)
            sr = torch.from_numpy(gather_windows(self.view.right, ex)).to(dev)
            extra = self.model.normalize(torch.where(is_left[alone], sr, sl))
            out["source"] = torch.cat([out["source"], extra])
        out["delta_index"] = torch.from_numpy(delta_index).to(dev)
        return out

    def _draws(self, step: int, batch: int):
        """Masks and source derangements of this rank's ``batch`` windows of global batch ``step``.

        Drawn for the whole global batch from (seed, step) and sliced by rank, so a DDP run sees
        exactly the masks of the single-process run with the same global batch.
        """
        cfg, G, lo = self.cfg, self.cfg.batch_size, self.ctx.rank * batch
        gen = torch.Generator().manual_seed(step_seed(cfg.seed, step, STREAM_MASK))
        full = sample_functional_mask(self.layout, G, self.model_cfg.num_patches, gen, self.objective.p_distractor)
        masks = FunctionalMask(full.primary[lo:lo + batch], full.masked[lo:lo + batch],
                               full.group_index[lo:lo + batch]).to(self.ctx.device)
        perm = None
        if self.step_module.use_layout:
            pgen = torch.Generator().manual_seed(step_seed(cfg.seed, step, STREAM_PERM))
            perm = random_derangements(G, self.layout.num_regions, pgen)[lo:lo + batch].to(self.ctx.device)
        return masks, perm

    def train_step(self) -> dict[str, float]:
        """Run optimizer step ``self.step`` and advance; returns its scalar metrics."""
        s, cfg = self.step, self.cfg
        torch.manual_seed(step_seed(cfg.seed, s, STREAM_TORCH, self.ctx.rank))  # dropout etc.
        batch = self.sampler.batch(s)
        t = self._tensors(batch)
        masks, perm = self._draws(s, batch.index.size)
        lr = lr_at(s, cfg, self.total_steps)
        for group in self.optimizer.param_groups:
            group["lr"] = lr
        self.step_module.train()
        z_t, out = self._forward(t, masks, perm)
        self.optimizer.zero_grad(set_to_none=True)
        if self.student_copy is not None:
            self.student_copy.zero_grad()
        out["loss"].backward()
        if self.student_copy is not None:
            self.student_copy.push_grads()
        params = [p for p in self.model.parameters() if p.requires_grad]
        if cfg.grad_clip > 0:
            grad_norm = float(torch.nn.utils.clip_grad_norm_(params, cfg.grad_clip))
        else:
            grads = [p.grad.norm() for p in params if p.grad is not None]
            grad_norm = float(torch.linalg.vector_norm(torch.stack(grads))) if grads else 0.0
        self.optimizer.step()
        momentum = self.teacher.update(self.model.encoder, s)
        self.step = s + 1
        zt_stats, zh_stats = collapse_stats(z_t), collapse_stats(out["z_hat"])
        metrics = {k: float(v.detach()) for k, v in out.items() if k not in ("z_hat", "e_plus") and v.dim() == 0}
        metrics.update(lr=lr, momentum=momentum, teacher_init_fraction=self.teacher_init_fraction(),
                       grad_norm=grad_norm, delta_fallback=batch.delta_fallback,
                       zt_std_ratio=zt_stats["batch_std_ratio"], zhat_std_ratio=zh_stats["batch_std_ratio"],
                       zt_mean_norm=zt_stats["mean_norm"])
        if batch.partner is not None:
            metrics["delta_unpaired"] = batch.delta_unpaired
        return metrics

    def _forward(self, t: dict[str, torch.Tensor], masks: FunctionalMask, perm: torch.Tensor | None):
        """EMA targets and the student's loss terms of one batch, in the compute dtype."""
        cast = (lambda x: x) if self.student_copy is None else self.student_copy.cast
        if self.student_copy is not None:
            self.student_copy.pull()
            self.teacher_copy.pull()
        z_t = self.teacher_fn(cast(t["target"])).float()
        extra, source = {}, cast(t["source"])
        if "delta_index" in t:
            extra["delta_index"] = t["delta_index"]
            if self.compiled:  # unpaired extras change the source count now and then: one graph for all counts
                torch._dynamo.mark_dynamic(source, 0)
        out = self.ddp(cast(t["target"]), source, cast(t.get("shifted")), t["hand"], masks.masked,
                       masks.primary, z_t, perm, **extra)
        return z_t, out

    @torch.no_grad()
    def probe_loss(self, probe_step: int = 0, batches: int = 2) -> dict[str, float]:
        """Objective on fixed batches (those of steps ``probe_step`` ..), without training.

        The windows, directions, masks, Delta sources and permutations are the ones optimizer step
        ``probe_step + i`` draws, so two calls before/after training compare like with like.

        Returns:
            mean ``loss``, ``comp``, ``sync``, ``layout`` and the target spread ``zt_std_ratio``.
        """
        saved = self.step
        acc: dict[str, float] = {}
        self.step_module.eval()
        try:
            for i in range(batches):
                self.step = probe_step + i
                batch = self.sampler.batch(self.step)
                t = self._tensors(batch)
                masks, perm = self._draws(self.step, batch.index.size)
                z_t, out = self._forward(t, masks, perm)
                vals = {k: float(out[k]) for k in ("loss", "comp", "sync", "layout")}
                vals["zt_std_ratio"] = collapse_stats(z_t)["batch_std_ratio"]
                for k, v in vals.items():
                    acc[k] = acc.get(k, 0.0) + v / batches
        finally:
            self.step = saved
        return acc

    # ------------------------------------------------------------------ loop
    def schedule_report(self) -> dict[str, Any]:
        """Length of the run and what its EMA schedule leaves of the teacher's random initialisation."""
        end_fraction = self.teacher_init_fraction(self.total_steps)
        return {"total_steps": self.total_steps, "epochs": round(self.sampler.epoch_of(self.total_steps), 4),
                "train_windows": int(self.train_index.size), "teacher_init_fraction_at_end": end_fraction,
                "too_short": end_fraction > TEACHER_INIT_LIMIT}

    def _probe(self, mlog: MetricsLog, bar: Any) -> bool:
        """Online probe at this step (rank 0): log it; True when the plateau rule says stop."""
        scores = self.online_probe.score(self.model)
        rec = {"step": self.step, "epoch": round(self.sampler.epoch_of(self.step), 4),
               **{f"probe_{k}": v for k, v in scores.items()},
               **{f"probe_{k}_random_init": v for k, v in self.random_init_scores.items()}}
        self.probe_history.append(rec)
        mlog.write({"event": "online_probe", **rec})
        _write_line(bar, f"online probe step {self.step}: " + ", ".join(
            f"{k} {scores[k]:.3f} (random init {self.random_init_scores[k]:.3f})" for k in scores))
        patience = self.cfg.plateau_patience
        if not patience or len(self.probe_history) <= patience:
            return False
        best_before = max(r["probe_phase"] for r in self.probe_history[:-patience])
        return all(r["probe_phase"] <= best_before for r in self.probe_history[-patience:])

    def run(self, stop_after: int | None = None, budget_s: float | None = None) -> PretrainResult:
        """Train from the current step to the run's total steps (or to ``stop_after``), logging and checkpointing.

        Args:
            stop_after: stop once this absolute step count is reached (an "interruption"; the
                schedules still span the whole run).
            budget_s: stop (resumably) once this much wall time has passed in this call.
        """
        main = self.ctx.is_main
        total = self.total_steps
        end = total if stop_after is None else min(total, int(stop_after))
        start = self.step
        if start >= end:
            log.info("pretrain: already at step %d of %d; nothing to do", start, total)
            return PretrainResult(self.run_dir, start, start, total, 0.0, 0.0, {}, 0)
        mlog = MetricsLog(self.run_dir / METRICS_FILE, resume_step=start if start > 0 else None, enabled=main)
        bar = _progress(total=total, initial=start, enabled=main and self.progress)
        sched = self._log_schedule(mlog, bar, start)
        seg = _Segment(start=start, stop_reason="finished" if end == total else "stop_after")
        try:
            if self.online_probe is not None and start == 0:
                self._probe(mlog, bar)
            while self.step < end:
                m = self.train_step()
                s = self.step
                if s % self.cfg.log_every == 0 or s == end:
                    self._log_step(mlog, bar, m, seg)
                bar.update(1)
                if self._checkpoint_or_stop(mlog, bar, end, budget_s, seg):
                    break
        finally:
            bar.close()
        return self._finish(seg, sched)

    def _log_schedule(self, mlog: MetricsLog, bar: Any, start: int) -> dict[str, Any]:
        """Log the run's schedule (rank 0), warning when it is too short for its EMA; returns the report."""
        sched = self.schedule_report()
        if self.ctx.is_main:
            mlog.write({"event": "schedule", "step": start, **sched})
            if sched["too_short"]:
                msg = (f"run too short for its EMA schedule: after {self.total_steps} steps ({sched['epochs']:g}"
                       f" epochs) {100 * sched['teacher_init_fraction_at_end']:.1f} % of the teacher is still its"
                       f" random initialisation (limit {100 * TEACHER_INIT_LIMIT:g} %); train longer or lower"
                       " momentum_start")
                mlog.write({"event": "schedule_warning", "step": start, "message": msg})
                _write_line(bar, "WARNING " + msg)
        return sched

    def _log_step(self, mlog: MetricsLog, bar: Any, m: dict[str, float], seg: _Segment) -> None:
        """One ``log_every`` line: rank-averaged metrics, windows/s, and a collapse warning below the floor."""
        s = self.step
        now = time.perf_counter()
        m = dist_glue.all_reduce_mean(m, self.ctx)
        m["windows_per_s"] = (s - seg.steps_last) * self.cfg.batch_size / max(now - seg.t_last, 1e-9)
        seg.t_last, seg.steps_last = now, s
        mlog.write({"step": s, "epoch": round(self.sampler.epoch_of(s), 4), **m})
        collapsed = [k for k in ("zt_std_ratio", "zhat_std_ratio") if m[k] < self.objective.collapse_std_ratio]
        if collapsed:
            seg.warnings += 1
            msg = (f"step {s}: possible representation collapse: "
                   + ", ".join(f"{k}={m[k]:.4f}" for k in collapsed)
                   + f" < floor {self.objective.collapse_std_ratio}")
            mlog.write({"event": "collapse_warning", "step": s, "message": msg})
            if self.ctx.is_main:
                _write_line(bar, "WARNING " + msg)
        seg.final = m
        bar.set_postfix({k: f"{m[k]:.3f}" for k in ("loss", "comp", "sync", "layout") if k in m})

    def _checkpoint_or_stop(self, mlog: MetricsLog, bar: Any, end: int, budget_s: float | None,
                            seg: _Segment) -> bool:
        """Probe, snapshot and save as scheduled; True when the plateau rule or the wall-time budget stops the run."""
        cfg, s = self.cfg, self.step
        plateau = (self.online_probe is not None and (s % cfg.probe_every == 0 or s == end)
                   and self._probe(mlog, bar))
        out_of_time = budget_s is not None and time.perf_counter() - seg.t0 >= budget_s
        if self.ctx.distributed and (budget_s is not None or cfg.plateau_patience):
            # every rank must stop at the same step: rank 0 alone probes, clocks differ
            flags = dist_glue.all_reduce_mean({"plateau": float(plateau), "time": float(out_of_time)}, self.ctx)
            plateau, out_of_time = flags["plateau"] > 0, flags["time"] > 0
        if cfg.snapshot_every and (s % cfg.snapshot_every == 0 or s == end):
            self.save_snapshot()
        if s % cfg.checkpoint_every == 0 or s == end or plateau or out_of_time:
            self.save()
        if not (plateau or out_of_time):
            return False
        seg.stop_reason = "plateau" if plateau else "wall-time budget"
        if self.ctx.is_main:
            mlog.write({"event": "stop", "step": s, "reason": seg.stop_reason})
            _write_line(bar, f"stopping at step {s}: {seg.stop_reason}")
        return True

    def _finish(self, seg: _Segment, sched: dict[str, Any]) -> PretrainResult:
        """The segment's result; rank 0 also writes the plots and ``run.json``."""
        cfg, start = self.cfg, seg.start
        seconds = time.perf_counter() - seg.t0
        done = self.step - start
        result = PretrainResult(self.run_dir, start, self.step, self.total_steps, seconds,
                                done * cfg.batch_size / max(seconds, 1e-9), seg.final, seg.warnings,
                                seg.stop_reason if self.step < self.total_steps else "finished")
        if self.ctx.is_main:
            records = read_jsonl(self.run_dir / METRICS_FILE)
            plot_loss_curve(records, self.run_dir / "loss_curve.png", title=f"pretraining ({cfg.variant})")
            plot_convergence(records, self.run_dir / "convergence.png", title=f"convergence ({cfg.variant})")
            write_json(self.run_dir / "run.json", {
                "variant": cfg.variant, **self.run_identity("train_config", "model_config", "objective", "cache"),
                "parameters": self.model.num_parameters(), "world_size": self.ctx.world_size,
                "schedule": sched, "teacher_init_fraction": self.teacher_init_fraction(),
                "epochs_seen": round(self.sampler.epoch_of(self.step), 4), "online_probe": self.probe_history,
                "last_segment": {"start_step": start, "end_step": self.step, "seconds": round(seconds, 2),
                                 "stop_reason": result.stop_reason,
                                 "windows_per_s": round(result.windows_per_s, 3), "dtype": cfg.dtype,
                                 "torch_threads": torch.get_num_threads()},
                "final_metrics": seg.final, "collapse_warnings": seg.warnings,
                "provenance": provenance(),
            })
        return result


@dataclass
class _Segment:
    """Loop state of one :meth:`Pretrainer.run` call (wall clock, throughput window, warnings, last metrics)."""

    start: int
    stop_reason: str
    t0: float = field(default_factory=time.perf_counter)
    t_last: float = 0.0
    steps_last: int = 0
    warnings: int = 0
    final: dict[str, float] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.t_last, self.steps_last = self.t0, self.start


class _NullBar:
    def update(self, n: int = 1) -> None:  # noqa: D102 - tqdm-compatible no-op
        pass

    def set_postfix(self, *a: Any, **k: Any) -> None:  # noqa: D102
        pass

    def close(self) -> None:  # noqa: D102
        pass


def _progress(total: int, initial: int, enabled: bool):
    if not enabled:
        return _NullBar()
    from tqdm import tqdm

    return tqdm(total=total, initial=initial, desc="pretrain", unit="step", dynamic_ncols=True, file=sys.stderr)


def _write_line(bar: Any, msg: str) -> None:
    if hasattr(bar, "write"):
        bar.write(msg, file=sys.stderr)
    else:
        print(msg, file=sys.stderr)
