"""``biview-touch demo``: simulated gloves and the inference node over DDS, watched live in the terminal.

Starts ``glove_sim_node`` (synthetic-corpus sessions at 60 Hz) and ``inference_node`` (the shipped
model, or ``--model PATH``) as separate processes on a free ``ROS_DOMAIN_ID`` of its own (localhost
discovery), shows per hand the predicted phase, contact and transition probabilities next to the
simulator's ground truth, input rates and latency for ``--duration`` seconds, prints a summary
(frames, inferences, drops, latency p50/p99, agreement of the predicted phase with the ground truth)
and exits 0. Ctrl-C stops both children and prints the summary so far (exit 130). Settings:
``config/demo.yaml``.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar

from biview_touch_ros.core.resources import model_path
from biview_touch_ros.core.schema import Field, Settings
from biview_touch_ros.core.vocab import PHASE_CLASSES
from biview_touch_ros.ros.graph_probe import GraphProbe, Received
from biview_touch_ros.ros.processes import MAX_DOMAIN_ID, ManagedProcess
from biview_touch_ros.stream.sync import SIDES as HANDS

PHASES = PHASE_CLASSES  # the order of <hand>/phase/<class> in ~/prediction and of the simulator's phase index
DEFAULT_MODEL = "biview_small.pt"


class DemoError(RuntimeError):
    """The demo cannot run (a child failed to start); exit code 1 (a bad ``demo.yaml``: ConfigError, also 1)."""


class NoModelError(DemoError):
    """No checkpoint to serve; exit code 2."""


def _positive(doc: str) -> Field:
    return Field("float", lo=0.0, lo_open=True, doc=doc)


@dataclass(frozen=True)
class DemoSettings(Settings):
    """``config/demo.yaml``: the demo's timing, model, ROS domain and the children's parameter overrides."""

    TABLE: ClassVar = {
        "duration_s": _positive("live view length (s), counted from the moment the node is active"),
        "model": Field("str", empty_ok=True, doc="checkpoint to serve; empty = the shipped models/biview_small.pt"),
        "domain_range": Field("int_range", lo=0, hi=MAX_DOMAIN_ID, doc="the demo picks a free ROS_DOMAIN_ID in "
                              "[low, high]"),
        "domain_probe_s": Field("float", lo=0.0, doc="listen this long for other nodes before taking a domain (s)"),
        "domain_attempts": Field("int", lo=1, doc="domains tried at most"),
        "startup_timeout_s": _positive("node + simulator must be up within this (s)"),
        "refresh_s": _positive("live view redraw period on a terminal (s)"),
        "plain_period_s": _positive("status line period when stdout is not a terminal (s)"),
        "ground_truth_match_ms": Field("float", lo=0.0, doc="a prediction is compared with the simulator's label "
                                       "within this of its stamp (ms)"),
        "stop_grace_s": Field("float", lo=0.0, doc="SIGINT -> SIGTERM -> SIGKILL escalation per child (s)"),
        "node_parameters": Field("any_map", doc="`-p name:=value` overrides of inference_node (it validates them)"),
        "sim_parameters": Field("any_map", doc="`-p name:=value` overrides of glove_sim_node (it validates them)"),
    }
    FILE: ClassVar[str] = "demo.yaml"
    WHAT: ClassVar[str] = "demo settings"

    duration_s: float
    model: str
    domain_range: tuple[int, int]
    domain_probe_s: float
    domain_attempts: int
    startup_timeout_s: float
    refresh_s: float
    plain_period_s: float
    ground_truth_match_ms: float
    stop_grace_s: float
    node_parameters: Any
    sim_parameters: Any


def load_demo_config(path: str | os.PathLike | None = None) -> DemoSettings:
    """``config/demo.yaml`` (or ``path``).

    Raises:
        ConfigError: unknown / missing keys or bad values, naming the file and the key.
    """
    return DemoSettings.load(path)


def resolve_model(explicit: str | None, configured: str) -> Path:
    """The checkpoint to serve, or a :class:`DemoError` telling how to get one."""
    given = explicit or configured
    if given:
        p = Path(given).expanduser()
        if not p.is_file():
            raise NoModelError(f"model checkpoint not found: {p}")
        return p
    try:
        return model_path(DEFAULT_MODEL)
    except FileNotFoundError:
        raise NoModelError(
            f"no trained model: models/{DEFAULT_MODEL} is not in this checkout yet. It is produced by the "
            "training pipeline (corpus -> windows -> pretrain -> probe; see the README, 'Training the shipped "
            "model', and models/MODEL_CARD.md). To run the demo with another checkpoint: "
            "biview-touch demo --model PATH/TO/checkpoint.pt"
        ) from None


def ros_param_args(params: dict[str, Any]) -> list[str]:
    """``{"stride": 5}`` -> ``["-p", "stride:=5"]`` (booleans as true/false)."""
    out: list[str] = []
    for k, v in params.items():
        text = ("true" if v else "false") if isinstance(v, bool) else str(v)
        out += ["-p", f"{k}:={text}"]
    return out


@dataclass
class Agreement:
    """Running agreement of predicted phase / contact with the simulator's ground truth, per hand."""

    phase_hits: dict[str, int] = field(default_factory=lambda: {h: 0 for h in HANDS})
    contact_hits: dict[str, int] = field(default_factory=lambda: {h: 0 for h in HANDS})
    n: dict[str, int] = field(default_factory=lambda: {h: 0 for h in HANDS})
    last_truth: dict[str, str] = field(default_factory=lambda: {h: "?" for h in HANDS})

    def add(self, rec: Received, probe: GraphProbe, tol_ns: int) -> None:
        for hand in HANDS:
            gt = probe.ground_truth_at(hand, rec.stamp_ns, tol_ns)
            if gt is None or gt.get(f"{hand}/phase", -1) < 0:
                continue
            truth = int(gt[f"{hand}/phase"])
            pred = max(range(len(PHASES)), key=lambda k: rec.values[f"{hand}/phase/{PHASES[k]}"])
            self.n[hand] += 1
            self.phase_hits[hand] += int(pred == truth)
            self.contact_hits[hand] += int((rec.values[f"{hand}/contact"] >= 0.5) == (gt[f"{hand}/contact"] >= 0.5))
            self.last_truth[hand] = PHASES[truth]

    def rate(self, hand: str, what: str = "phase") -> float | None:
        hits = self.phase_hits if what == "phase" else self.contact_hits
        return hits[hand] / self.n[hand] if self.n[hand] else None


def _pct(v: float | None) -> str:
    return "  n/a" if v is None else f"{100 * v:5.1f}%"


def _ms(v: Any) -> str:
    try:
        f = float(v)
    except (TypeError, ValueError):
        return "n/a"
    return "n/a" if f != f else f"{f:.1f} ms"


def render(probe: GraphProbe, rec: Received | None, agree: Agreement, elapsed: float, duration: float,
           domain: int) -> list[str]:
    """The live view's lines."""
    inp, inf = probe.status("inputs"), probe.status("inference")
    sess = probe.sessions[-1] if probe.sessions else {}
    task = f"{sess.get('session_id', '?')} {sess.get('task', '?')} ({sess.get('roles', {}).get('active', '?')} active)"
    lines = [f"BiView-Touch live  t={elapsed:5.1f}/{duration:g} s  ROS_DOMAIN_ID={domain}  session {task}",
             f"{'hand':6} {'predicted phase':24} {'truth':15} {'contact':8} transition p (per horizon)"]
    for hand in HANDS:
        if rec is None:
            lines.append(f"{hand:6} (waiting for the first prediction)")
            continue
        probs = [rec.values[f"{hand}/phase/{c}"] for c in PHASES]
        k = max(range(len(PHASES)), key=probs.__getitem__)
        trans = "  ".join(f"{n.rsplit('/', 1)[-1]} {v:.2f}" for n, v in rec.values.items()
                          if n.startswith(f"{hand}/transition/"))
        lines.append(f"{hand:6} {PHASES[k] + f' ({probs[k]:.2f})':24} {agree.last_truth[hand]:15} "
                     f"{rec.values[f'{hand}/contact']:<8.2f} {trans}")
    if rec is not None:
        wrist = max((n for n in rec.values if n.startswith("wrist/")), key=rec.values.__getitem__)
        lines.append(f"wrist  {wrist.split('/', 1)[1]} ({rec.values[wrist]:.2f})")
    lines.append(
        f"inputs L {float(inp.get('left.rate_hz', 'nan')):5.1f} Hz  R {float(inp.get('right.rate_hz', 'nan')):5.1f} Hz"
        f" | inferences {inf.get('inferences', 0)} | latency p50 {_ms(inf.get('latency_ms.p50'))}"
        f" p99 {_ms(inf.get('latency_ms.p99'))} | phase agreement L {_pct(agree.rate('left'))}"
        f" R {_pct(agree.rate('right'))}")
    return lines


def summary(probe: GraphProbe, agree: Agreement, elapsed: float, domain: int, logs: Path,
            received_predictions: int) -> list[str]:
    """The closing summary's lines."""
    inp, sync, inf = probe.status("inputs"), probe.status("sync"), probe.status("inference")
    bad = {h: sum(int(v) for k, v in inp.items() if k.startswith(f"{h}.dropped.")) for h in HANDS}
    sync_drops = ", ".join(f"{k.replace('.dropped.', ' ')} {v}" for k, v in sync.items()
                           if ".dropped." in k and v not in ("0", 0)) or "none"
    lat = f"p50 {_ms(inf.get('latency_ms.p50'))}  p99 {_ms(inf.get('latency_ms.p99'))}"
    infer = f"p50 {_ms(inf.get('inference_ms.p50'))}  p99 {_ms(inf.get('inference_ms.p99'))}"
    contact = f"left {_pct(agree.rate('left', 'contact'))}  right {_pct(agree.rate('right', 'contact'))}"
    sessions = ", ".join(f"{s.get('session_id')} {s.get('task')}" for s in probe.sessions) or "(none seen)"
    return [
        f"BiView-Touch demo summary ({elapsed:.1f} s live, ROS_DOMAIN_ID {domain})",
        f"  model              {inf.get('model_id', '(unknown)')}",
        f"  frames received    left {inp.get('left.received', 0)}  right {inp.get('right.received', 0)}"
        f"  (invalid dropped: left {bad['left']}, right {bad['right']})",
        f"  paired frames      {sync.get('pairs', 0)}  (sync drops: {sync_drops})",
        f"  inferences         {inf.get('inferences', 0)} published, {received_predictions} received here, "
        f"{inf.get('window_dropped_latest_only', 0)} windows dropped by the latest-only slot",
        f"  latency            stamp->publish {lat}; inference {infer}",
        f"  phase agreement    left {_pct(agree.rate('left'))} (n={agree.n['left']})  right "
        f"{_pct(agree.rate('right'))} (n={agree.n['right']})  vs. the simulator's force-derived ground truth",
        f"  contact agreement  {contact}",
        f"  sessions played    {sessions}",
        f"  logs               {logs}",
    ]


def check_children(children: list[ManagedProcess]) -> None:
    """Raise :class:`DemoError` (with its log's end) if a child exited."""
    for c in children:
        rc = c.poll()
        if rc is not None:
            tail = "\n".join(c.output().strip().splitlines()[-15:])
            raise DemoError(f"{c.name} exited with code {rc} during the demo; its log ({c.log_path}) ends:\n{tail}")
