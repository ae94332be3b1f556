"""``biview-touch demo``: simulated gloves and the inference node over DDS, watched live in the terminal.

Starts ``glove_sim_node`` and ``inference_node`` as child processes on a free ``ROS_DOMAIN_ID``,
shows the predictions next to the simulator's ground truth for ``--duration`` seconds and prints a
summary (:mod:`biview_touch_ros.ros.demo`: settings, view, agreement). ``--view PORT`` also starts
``view_node`` (the browser view, :mod:`biview_touch_ros.ros.view_node`) on that port. Exit codes: 0
done, 130 after Ctrl-C (every child stopped), 1 a failed demo, 2 no model.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

from biview_touch_ros.core.schema import ConfigError
from biview_touch_ros.ros.demo import (
    Agreement,
    DemoError,
    DemoSettings,
    NoModelError,
    check_children,
    load_demo_config,
    render,
    resolve_model,
    ros_param_args,
    summary,
)
from biview_touch_ros.ros.graph_probe import GraphProbe
from biview_touch_ros.ros.processes import ManagedProcess, executable, pick_free_domain, ros_env
from biview_touch_ros.ros.view_state import ViewSettings
from biview_touch_ros.stream.settings import ms_to_ns


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``biview-touch demo``."""
    parser.add_argument("--duration", type=float, default=None, help="seconds of live view (default: demo.yaml)")
    parser.add_argument("--model", default=None, help="checkpoint to serve (default: models/biview_small.pt)")
    parser.add_argument("--domain-id", type=int, default=None, help="ROS_DOMAIN_ID to use (default: a free one)")
    parser.add_argument("--config", default=None, help="demo settings (default: config/demo.yaml)")
    parser.add_argument("--no-live", action="store_true", help="plain status lines instead of the live view")
    parser.add_argument("--view", type=int, default=None, metavar="PORT",
                        help="also serve the live browser view on PORT (biview-touch view; host from config/view.yaml)")


@dataclass
class _Run:
    """One demo run's state (kept when Ctrl-C interrupts it)."""

    cfg: DemoSettings
    domain: int
    logs: Path
    live: bool
    children: list[ManagedProcess] = field(default_factory=list)
    probe: GraphProbe | None = None
    agree: Agreement = field(default_factory=Agreement)
    started: float = 0.0
    received: int = 0
    view_port: int | None = None


def _start(run: _Run, model: Path) -> None:
    """Both children, then the probe; waits until the inference node is active."""
    cfg, logs = run.cfg, run.logs
    env = ros_env(run.domain, ros_home=os.environ.get("ROS_HOME") or str(logs / "ros_home"))
    run.children.append(ManagedProcess([*executable("glove_sim_node"), "--ros-args",
                                        *ros_param_args(dict(cfg.sim_parameters))],
                                       env, logs / "glove_sim_node.log", "glove_sim_node"))
    run.children.append(ManagedProcess([*executable("inference_node"), "--ros-args", "-p", f"model_path:={model}",
                                        *ros_param_args(dict(cfg.node_parameters))],
                                       env, logs / "inference_node.log", "inference_node"))
    if run.view_port is not None:
        run.children.append(ManagedProcess([*executable("view_node"), "--port", str(run.view_port)],
                                           env, logs / "view_node.log", "view_node"))
        print(f"live view: http://{ViewSettings.load().host}:{run.view_port}/ (log {logs / 'view_node.log'})",
              flush=True)
    run.probe = probe = GraphProbe(run.domain, sim_fqn="/glove_sim_node", max_records=20000, name="biview_demo_view")
    print("starting the simulated gloves and the inference node (model load + warm-up) ...", flush=True)
    deadline = time.monotonic() + cfg.startup_timeout_s
    while not (probe.diagnostics_count > 0 and probe.status("inference").get("lifecycle_active") == "True"):
        check_children(run.children)
        if time.monotonic() > deadline:
            raise DemoError(f"the inference node did not become active within {cfg.startup_timeout_s} s; "
                            f"see {logs / 'inference_node.log'}")
        time.sleep(0.1)


def _watch(run: _Run, duration: float) -> float:
    """The live view for ``duration`` s; returns the seconds watched."""
    cfg, probe = run.cfg, run.probe
    assert probe is not None
    run.started = time.monotonic()
    tol_ns = ms_to_ns(cfg.ground_truth_match_ms)
    period = cfg.refresh_s if run.live else cfg.plain_period_s
    next_draw = run.started
    seen = 0
    while (elapsed := time.monotonic() - run.started) < duration:
        check_children(run.children)
        recs = probe.snapshot()
        for rec in recs[seen:]:
            run.agree.add(rec, probe, tol_ns)
        seen = run.received = len(recs)
        if time.monotonic() >= next_draw:
            lines = render(probe, recs[-1] if recs else None, run.agree, elapsed, duration, run.domain)
            sys.stdout.write("\x1b[H\x1b[2J" + "\n".join(lines) + "\n" if run.live else lines[-1] + "\n")
            sys.stdout.flush()
            next_draw += period
        time.sleep(0.05)
    probe.wait_for_diagnostics(1, timeout=3.0)
    for rec in probe.snapshot()[seen:]:
        run.agree.add(rec, probe, tol_ns)
    run.received = len(probe.snapshot())
    return elapsed


def run_demo(args: argparse.Namespace) -> int:
    """Run the demo; returns the exit code (0, or 130 after Ctrl-C)."""
    cfg = load_demo_config(args.config)
    model = resolve_model(args.model, cfg.model)
    duration = float(args.duration if args.duration is not None else cfg.duration_s)
    if not duration > 0:
        raise DemoError(f"--duration must be > 0 s, got {duration}")
    view_port = getattr(args, "view", None)
    if view_port is not None and not 0 < view_port <= 65535:
        raise DemoError(f"--view: expected a TCP port in 1..65535, got {view_port}")
    lo, hi = cfg.domain_range
    domain = args.domain_id if args.domain_id is not None else pick_free_domain(
        lo, hi, cfg.domain_probe_s, cfg.domain_attempts)
    run = _Run(cfg, domain, Path(tempfile.mkdtemp(prefix="biview-demo-")), sys.stdout.isatty() and not args.no_live,
               view_port=view_port)
    print(f"biview-touch demo: ROS_DOMAIN_ID={domain}, model {model}, logs in {run.logs}", flush=True)
    elapsed = 0.0
    interrupted = False
    try:
        _start(run, model)
        elapsed = _watch(run, duration)
    except KeyboardInterrupt:
        interrupted = True
        elapsed = time.monotonic() - run.started if run.started else 0.0
    finally:
        for c in reversed(run.children):
            c.stop(cfg.stop_grace_s)
    if run.probe is not None:
        print("\n".join(summary(run.probe, run.agree, elapsed, domain, run.logs, run.received)), flush=True)
        run.probe.close()
    if interrupted:
        print("interrupted: both children stopped", file=sys.stderr)
        return 130
    return 0


def main(args: argparse.Namespace | None = None) -> int:
    """``biview-touch demo`` (``args`` None: ``sys.argv``); returns the exit code."""
    if args is None:
        parser = argparse.ArgumentParser(prog="biview-touch demo", description=__doc__.splitlines()[0])
        add_arguments(parser)
        args = parser.parse_args(sys.argv[1:])
    try:
        return run_demo(args)
    except (DemoError, ConfigError) as exc:
        print(f"biview-touch demo: {exc}", file=sys.stderr)
        return 2 if isinstance(exc, NoModelError) else 1


if __name__ == "__main__":
    sys.exit(main())
