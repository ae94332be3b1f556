"""Bimanual task programs modelled on the BVT-20 task families, and their coupling ground truth.

Each *family* is a program over the two roles (active, support) written with
:class:`~.program.ProgramBuilder`; its numbers (forces, durations, distances, grasps) come from the
task's ``params`` in the corpus YAML, validated against the family's :data:`FAMILIES` spec and read
into a frozen record (``p.reach_m``). Most programs open with :func:`reach_and_grasp` (one hand
reaches and grasps); the two-handed carries with :func:`_grasp_together`. A family is either
*cyclic* (one call = one repetition; the session packs repetitions) or *whole-session* (one call
fills the session: used where the two hands run independently, so that no shared cycle structure
couples them).

Families: ``handover`` (T07, T20), ``supported_loading`` (T08), ``bilateral_lift`` (T09/T15),
``insertion_holder`` (T01/T02/T18: failed misaligned attempts, aligned insertion, removal),
``rotational_tool`` (T12/T03/T04), ``transport`` (T19: carrying with load changes),
``asymmetric_motion`` (T13: no tactile coupling, motion only), ``independent_inserts`` (T14: no
coupling), ``buckle`` (T17: handovers + misaligned attempt + fastening + separation).

Coupling (``coupling`` of a task, see :mod:`.physics`): per direction ``support<-active`` /
``active<-support`` a lag range (s) and blocks ``{target: [regions], source: [regions], gain}``;
a block adds ``gain / len(target)`` to ``M[i, j]`` for every target ``i`` and source ``j``, i.e. a
fraction ``gain`` of the source block's force is passed to the target block, split evenly. A block
with ``needs_contact: false`` (reaction blocks only, ``gain > 0``) is also added to ``M_free``: its
load reaches the target regions without prior contact (the object is pushed into the other hand).

Held object (``wrist_load`` of a task, optional): ``roles`` whose contacts carry the object (default
both) and its ``mass_kg`` range (default the config's ``wrist_load.mass_kg``); see :mod:`.physics`.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from biview_touch_ros.core.layout import HandLayout
from biview_touch_ros.core.schema import ConfigError, Field, check, check_map, record_type, thaw
from biview_touch_ros.data.corpus.physics import Contact
from biview_touch_ros.data.corpus.program import ROLES, ProgramBuilder

F = Field
DIRECTIONS = ("support<-active", "active<-support")

R = F("range", lo=0.0, hi=1000.0)  # a non-negative [lo, hi] range
IR = F("int_range", lo=0, hi=1000)
#: region -> share of a grasp's force (normalized); becomes a (K,) share vector
SHARES = F("str_map", item=F("float", lo=0.0, hi=1000.0), doc="region shares of a grasp")
REACH = {"reach_m": R, "reach_s": R}
#: fractions (load, hold, unload) of a timed load event's duration; validated to sum to 1
SHAPE = F("vec", n=3, lo=0.0, hi=1.0, doc="(load, hold, unload) fractions summing to 1")

#: a family's validated parameters: a frozen record with one attribute per key of its spec
#: (ranges as tuples, grasps as (K,) share vectors, lists as tuples)
Params = Any


# ====================================================================== programs
def _other(role: str) -> str:
    return "support" if role == "active" else "active"


def reach_and_grasp(b: ProgramBuilder, p: Params, role: str, t0: float, shares: np.ndarray,
                    peak_n: tuple[float, float], load_s: tuple[float, float], hold_s: tuple[float, float] | None = None,
                    unload_s: tuple[float, float] | None = None) -> Contact:
    """The opening of a task: ``role`` reaches (``p.reach_m`` over ``p.reach_s``) from ``t0`` and grasps
    with ``shares`` when the reach ends.

    ``peak_n`` / ``load_s`` (and ``hold_s`` / ``unload_s`` for a timed grasp; ``hold_s=None`` leaves
    the contact open until a release) are ``[lo, hi]`` ranges, sampled in that order at the
    participant's force scale and speed.
    """
    r = b.reach(role, t0, p.reach_m, p.reach_s)
    return b.grasp(role, shares, b.force(peak_n), r.end, b.dur(load_s), None if hold_s is None else b.dur(hold_s),
                   0.0 if unload_s is None else b.dur(unload_s))


def _grasp_together(b: ProgramBuilder, p: Params, t0: float) -> tuple[Contact, Contact, float]:
    """Both hands reach (the support ``p.reach_lag_s`` later) and grasp one object with ``p.grasp``;
    returns both grasps and the time both hold it, after ``p.settle_s``."""
    ra = b.reach("active", t0, p.reach_m, p.reach_s)
    rs = b.reach("support", t0 + b.dur(p.reach_lag_s), p.reach_m, p.reach_s)
    ga = b.grasp("active", p.grasp, b.force(p.grip_n), ra.end, b.dur(p.grip_load_s))
    gs = b.grasp("support", p.grasp, b.force(p.grip_n), rs.end, b.dur(p.grip_load_s))
    return ga, gs, max(ga.hold_start, gs.hold_start) + b.dur(p.settle_s)


def _transfers(b: ProgramBuilder, p: Params, holder: str, hold: Contact, t: float, n: int
               ) -> tuple[str, Contact, float]:
    """``n`` hand-to-hand transfers of the held object; returns the final holder, its contact, time."""
    other = _other(holder)
    for _ in range(n):
        t += b.dur(p.hold_s)
        give = b.move(holder, t, b.dur(p.reach_s), dpos=(b.u(p.present_m), 0.0, 0.0))
        recv = b.reach(other, t + b.dur(p.reach_lag_s), p.reach_m, p.reach_s)
        t_grip = max(give.end, recv.end)
        new = b.grasp(other, p.grasp, b.force(p.peak_n), t_grip, b.dur(p.load_s))
        b.release(hold, at=new.t0 + new.touch_s + b.dur(p.overlap_s), unload_s=b.dur(p.unload_s))
        b.home(holder, hold.end, b.dur(p.reach_s))
        holder, other, hold = other, holder, new
        t = hold.hold_start
    return holder, hold, t


def handover(b: ProgramBuilder, p: Params, t0: float, end: float) -> None:
    """Pick up, pass the object between the hands ``transfers`` times, put it down."""
    hold = reach_and_grasp(b, p, "active", t0, p.grasp, p.peak_n, p.load_s)
    lift = b.move("active", hold.hold_start, b.dur(p.lift_s), dpos=(0.0, 0.0, b.u(p.lift_m)))
    holder, hold, t = _transfers(b, p, "active", hold, lift.end, b.ri(p.transfers))
    t += b.dur(p.hold_s)
    down = b.move(holder, t, b.dur(p.lift_s), dpos=(0.0, 0.0, -b.u(p.lift_m)))
    b.release(hold, at=down.end, unload_s=b.dur(p.unload_s))
    b.home(holder, hold.end, b.dur(p.reach_s))


def supported_loading(b: ProgramBuilder, p: Params, t0: float, end: float) -> None:
    """Support holds a box aloft; active inserts and removes blocks of different materials."""
    box = reach_and_grasp(b, p, "support", t0, p.hold_grasp, p.hold_peak_n, p.hold_load_s)
    lift_m = b.u(p.lift_m)
    lift = b.move("support", box.hold_start, b.dur(p.lift_s), dpos=(0.0, 0.0, lift_m))
    t = lift.end + b.dur(p.gap_s)
    for mat in p.materials:
        press = reach_and_grasp(b, p, "active", t, p.press_grasp, mat.peak_n, mat.load_s, mat.hold_s, mat.unload_s)
        b.move("active", press.t0, press.touch_s + press.load_s, dpos=(0.0, 0.0, -b.u(p.insert_depth_m)))
        pull = b.grasp("active", p.pull_grasp, b.force(p.pull_peak_n), press.end + b.dur(p.gap_s),
                       b.dur(p.pull_load_s), b.dur(p.pull_hold_s), b.dur(p.pull_unload_s))
        b.move("active", pull.hold_start, pull.hold_s + pull.unload_s, dpos=(0.0, 0.0, b.u(p.lift_m)))
        home = b.home("active", pull.end, b.dur(p.reach_s))
        t = home.end + b.dur(p.gap_s)
    down = b.move("support", t, b.dur(p.lift_s), dpos=(0.0, 0.0, -lift_m))
    b.release(box, at=down.end, unload_s=b.dur(p.hold_unload_s))
    b.home("support", box.end, b.dur(p.reach_s))


def bilateral_lift(b: ProgramBuilder, p: Params, t0: float, end: float) -> None:
    """Both hands grasp, lift, the active hand re-grips, both stabilize and place."""
    ga, gs, t = _grasp_together(b, p, t0)
    lift_s, lift_m, lag = b.dur(p.lift_s), b.u(p.lift_m), b.dur(p.follow_lag_s)
    sway = {"mod_amp": b.u(p.sway_amp), "mod_hz": b.u(p.sway_hz)}
    b.move("active", t, lift_s, dpos=(0.0, 0.0, lift_m))
    b.move("support", t + lag, lift_s, dpos=(0.0, 0.0, lift_m))
    la = b.load("active", ga, b.force(p.active_load_n), t, lift_s, **sway)
    ls = b.load("support", gs, b.force(p.support_load_n), t + lag, lift_s)
    t += lift_s + b.dur(p.hold_s)
    regrip = b.dur(p.regrip_s)
    b.release(la, at=t, unload_s=regrip)
    la = b.grasp("active", p.grasp, la.peak_n, t + regrip * b.u(p.regrip_overlap), regrip,
                 touch=False, **sway)
    t = la.hold_start + b.dur(p.hold_s)
    b.move("active", t, lift_s, dpos=(0.0, 0.0, -lift_m))
    b.move("support", t + lag, lift_s, dpos=(0.0, 0.0, -lift_m))
    b.release(la, at=t, unload_s=lift_s)
    b.release(ls, at=t + lag, unload_s=lift_s)
    t += lift_s + lag + b.dur(p.settle_s)
    b.release(ga, at=t, unload_s=b.dur(p.grip_unload_s))
    b.release(gs, at=t + b.dur(p.reach_lag_s), unload_s=b.dur(p.grip_unload_s))
    b.home("active", ga.end, b.dur(p.reach_s))
    b.home("support", gs.end, b.dur(p.reach_s))


def _misaligned_attempts(b: ProgramBuilder, p: Params, role: str, t: float, n: int) -> float:
    """``n`` failed, tilted insertion attempts with back-off and realignment; returns the end time."""
    grasps = p.misaligned_grasps
    for k in range(n):
        tilt = b.u(p.attempt_tilt_rad) * b.sign()
        tm = b.move(role, t, b.dur(p.attempt_move_s), drot=(0.0, tilt, 0.0))
        att = b.grasp(role, grasps[k % len(grasps)], b.force(p.attempt_peak_n), tm.end, b.dur(p.attempt_load_s),
                      b.dur(p.attempt_hold_s), b.dur(p.attempt_unload_s))
        b.move(role, att.hold_end, b.dur(p.attempt_move_s), dpos=(0.0, -b.u(p.backoff_m), 0.0),
               drot=(0.0, -tilt, 0.0))
        t = att.end + b.dur(p.retry_gap_s)
    return t


def insertion_holder(b: ProgramBuilder, p: Params, t0: float, end: float) -> None:
    """Support holds the receptacle; active fails misaligned attempts, inserts, then removes."""
    hold = reach_and_grasp(b, p, "support", t0, p.hold_grasp, p.hold_peak_n, p.hold_load_s)
    ra = b.reach("active", hold.hold_start, p.reach_m, p.reach_s)
    t = _misaligned_attempts(b, p, "active", ra.end, b.ri(p.failed_attempts))
    ins = b.grasp("active", p.press_grasp, b.force(p.insert_peak_n), t, b.dur(p.insert_load_s),
                  b.dur(p.insert_hold_s), b.dur(p.insert_unload_s))
    depth = b.u(p.insert_depth_m)
    b.move("active", ins.t0, ins.touch_s + ins.load_s, dpos=(0.0, depth, 0.0))
    rem = b.grasp("active", p.pull_grasp, b.force(p.pull_peak_n), ins.end + b.dur(p.retry_gap_s),
                  b.dur(p.pull_load_s), b.dur(p.pull_hold_s), b.dur(p.pull_unload_s))
    b.move("active", rem.hold_start, rem.hold_s + rem.unload_s, dpos=(0.0, -depth, b.u(p.backoff_m)))
    home = b.home("active", rem.end, b.dur(p.reach_s))
    b.release(hold, at=home.t0 + b.dur(p.retry_gap_s), unload_s=b.dur(p.hold_unload_s))
    b.home("support", hold.end, b.dur(p.reach_s))


def rotational_tool(b: ProgramBuilder, p: Params, t0: float, end: float) -> None:
    """Support holds the part; active turns a tool in ratcheting strokes to tighten, then loosen."""
    part = reach_and_grasp(b, p, "support", t0, p.hold_grasp, p.hold_peak_n, p.hold_load_s)
    tool = reach_and_grasp(b, p, "active", part.hold_start, p.tool_grasp, p.grip_n, p.grip_load_s)
    t = tool.hold_start + b.dur(p.stroke_gap_s)
    load_f, hold_f, unload_f = p.stroke_shape
    for direction, growth in ((1.0, p.torque_growth), (-1.0, 1.0 / (1.0 + p.torque_growth) - 1.0)):
        n = b.ri(p.strokes)
        for k in range(n):
            sd, ang = b.dur(p.stroke_s), b.u(p.stroke_rad) * direction
            counter = b.u(p.support_counter_rad) * direction
            peak = b.force(p.stroke_peak_n) * (1.0 + growth) ** (k - (n - 1) / 2)
            b.move("active", t, sd, drot=(0.0, 0.0, ang))
            b.move("support", t, sd, drot=(0.0, 0.0, -counter))
            b.load("active", tool, peak, t, sd * load_f, sd * hold_f, sd * unload_f)
            t += sd
            back = b.dur(p.return_s)
            b.move("active", t, back, drot=(0.0, 0.0, -ang))
            b.move("support", t, back, drot=(0.0, 0.0, counter))
            t += back + b.dur(p.stroke_gap_s)
    b.release(tool, at=t, unload_s=b.dur(p.grip_unload_s))
    b.home("active", tool.end, b.dur(p.reach_s))
    b.release(part, at=tool.end + b.dur(p.stroke_gap_s), unload_s=b.dur(p.hold_unload_s))
    b.home("support", part.end, b.dur(p.reach_s))


def transport(b: ProgramBuilder, p: Params, t0: float, end: float) -> None:
    """Both hands carry a tray back and forth; cartons are added between legs (load changes)."""
    ga, gs, t = _grasp_together(b, p, t0)
    load = b.u(p.empty_n)
    direction = 1.0
    for _leg in range(1 + b.ri(p.load_changes)):
        lift_s, lift_m, lag = b.dur(p.lift_s), b.u(p.lift_m), b.dur(p.follow_lag_s)
        carry_s, carry_m = b.dur(p.carry_s), b.u(p.carry_m) * direction
        for role, delay in (("active", 0.0), ("support", lag)):
            b.move(role, t + delay, lift_s, dpos=(0.0, 0.0, lift_m))
            b.move(role, t + delay + lift_s, carry_s, dpos=(0.0, carry_m, 0.0))
            b.move(role, t + delay + lift_s + carry_s, lift_s, dpos=(0.0, 0.0, -lift_m))
        sway = {"mod_amp": b.u(p.sway_amp), "mod_hz": b.u(p.sway_hz)}
        la = b.load("active", ga, load * b.who.force_scale * p.active_share, t, lift_s, carry_s, lift_s, **sway)
        b.load("support", gs, load * b.who.force_scale * (1.0 - p.active_share), t + lag, lift_s, carry_s, lift_s)
        t = la.end + lag + b.dur(p.settle_s)
        direction = -direction
        load += b.u(p.carton_n)
        t += b.dur(p.load_change_s)
    b.release(ga, at=t, unload_s=b.dur(p.grip_unload_s))
    b.release(gs, at=t + b.dur(p.reach_lag_s), unload_s=b.dur(p.grip_unload_s))
    b.home("active", ga.end, b.dur(p.reach_s))
    b.home("support", gs.end, b.dur(p.reach_s))


def asymmetric_motion(b: ProgramBuilder, p: Params, t0: float, end: float) -> None:
    """Active manipulates a block; the empty support hand mimics the motion without contact.

    The support hand's only contacts are sparse, independently timed brushes (Poisson).
    """
    t = t0
    while True:
        mark = b.checkpoint()
        g = reach_and_grasp(b, p, "active", t, p.grasp, p.peak_n, p.load_s)
        tm = g.hold_start
        for _ in range(b.ri(p.manipulations)):
            ms = b.dur(p.move_s)
            dpos = b.rng.normal(size=3)
            dpos *= b.u(p.move_m) / np.linalg.norm(dpos)
            drot = np.array([0.0, 0.0, b.u(p.move_rad) * b.sign()])
            scale, lag = b.u(p.mimic_scale), b.dur(p.mimic_lag_s)
            b.move("active", tm, ms, dpos=dpos, drot=drot)
            b.move("support", tm + lag, ms, dpos=dpos * scale, drot=drot * scale)
            back = b.dur(p.move_s)
            b.move("active", tm + ms, back, dpos=-dpos, drot=-drot)
            b.move("support", tm + ms + lag, back, dpos=-dpos * scale, drot=-drot * scale)
            tm += ms + back + lag + b.dur(p.pause_s)
        b.release(g, at=tm, unload_s=b.dur(p.unload_s))
        b.home("active", g.end, b.dur(p.reach_s))
        b.home("support", g.end, b.dur(p.reach_s))
        if b.end > end and mark[0]["active"] > 0:
            b.rollback(mark)
            break
        t = b.end + b.dur(p.pause_s)
    n = b.rng.poisson(p.brush_rate_hz * (end - t0))
    for ts in np.sort(b.rng.uniform(t0, end, size=n)):
        shares = np.zeros_like(p.grasp)
        shares[b.rng.choice(np.flatnonzero(p.brush_regions > 0))] = 1.0
        c = b.grasp("support", shares, b.u(p.brush_n), float(ts), b.dur(p.brush_s), b.dur(p.brush_s),
                    b.dur(p.brush_s), carries=False)
        if c.end > end:
            b.contacts["support"].pop()


def independent_inserts(b: ProgramBuilder, p: Params, t0: float, end: float) -> None:
    """Each hand inserts and withdraws its own insert on its own, independent schedule."""
    for role in ("active", "support"):
        t = t0 + b.u(p.start_spread_s)
        n_done = 0
        while True:
            mark = b.checkpoint()
            ins = reach_and_grasp(b, p, role, t, p.press_grasp, p.peak_n, p.load_s, p.hold_s, p.unload_s)
            depth = b.u(p.insert_depth_m)
            b.move(role, ins.t0, ins.touch_s + ins.load_s, dpos=(0.0, 0.0, -depth))
            pull = b.grasp(role, p.pull_grasp, b.force(p.pull_peak_n), ins.end + b.dur(p.pull_delay_s),
                           b.dur(p.load_s), b.dur(p.pull_hold_s), b.dur(p.unload_s))
            b.move(role, pull.hold_start, pull.hold_s + pull.unload_s, dpos=(0.0, 0.0, depth))
            home = b.home(role, pull.end, b.dur(p.reach_s))
            if home.end > end and n_done > 0:
                b.rollback(mark)
                break
            n_done += 1
            t = home.end + b.dur(p.gap_s)


def buckle(b: ProgramBuilder, p: Params, t0: float, end: float) -> None:
    """Handovers of the buckle, a misaligned connection attempt, aligned fastening, separation.

    After the handovers each hand holds one half; the active hand pushes its half into the
    support hand's (which braces), then the support thumb presses the release button and both
    hands pull apart.
    """
    hold = reach_and_grasp(b, p, "active", t0, p.grasp, p.peak_n, p.load_s)
    holder, hold, t = _transfers(b, p, "active", hold, hold.hold_start, b.ri(p.transfers))
    other = _other(holder)
    half = reach_and_grasp(b, p, other, t + b.dur(p.hold_s), p.grasp, p.peak_n, p.load_s)
    grip = {holder: hold, other: half}
    t = _misaligned_attempts(b, p, "active", half.hold_start + b.dur(p.hold_s), b.ri(p.failed_attempts))
    click = b.load("active", grip["active"], b.force(p.fasten_peak_n), t, b.dur(p.fasten_load_s), 0.0,
                   b.dur(p.fasten_unload_s))
    b.load("support", grip["support"], click.peak_n * p.brace_fraction, t, click.load_s, 0.0, click.unload_s)
    t = click.end + b.dur(p.hold_s)
    press = b.grasp("support", p.button_grasp, b.force(p.button_peak_n), t, b.dur(p.load_s),
                    b.dur(p.button_hold_s), b.dur(p.unload_s))
    sep_s = b.dur(p.separate_s)
    load_f, hold_f, unload_f = p.separate_shape
    for role in ROLES:
        b.move(role, press.hold_start, sep_s, dpos=(-b.u(p.separate_m), 0.0, 0.0))
        b.load(role, grip[role], b.force(p.separate_n), press.hold_start, sep_s * load_f, sep_s * hold_f,
               sep_s * unload_f)
    t = press.hold_start + sep_s + b.dur(p.hold_s)
    for role in ROLES:
        b.release(grip[role], at=t, unload_s=b.dur(p.unload_s))
        b.home(role, grip[role].end, b.dur(p.reach_s))
        t += b.dur(p.reach_lag_s)


# ====================================================================== family table
_HANDOVER = {**REACH, "grasp": SHARES, "peak_n": R, "load_s": R, "unload_s": R, "hold_s": R, "overlap_s": R,
             "present_m": R, "reach_lag_s": R, "transfers": IR}
_MISALIGNED = {"misaligned_grasps": F("list", min_len=1, item=SHARES), "failed_attempts": IR, "attempt_tilt_rad": R,
               "attempt_move_s": R, "attempt_peak_n": R, "attempt_load_s": R, "attempt_hold_s": R,
               "attempt_unload_s": R, "backoff_m": R, "retry_gap_s": R}
_HOLD = {"hold_grasp": SHARES, "hold_peak_n": R, "hold_load_s": R, "hold_unload_s": R}
_PULL = {"pull_grasp": SHARES, "pull_peak_n": R, "pull_load_s": R, "pull_hold_s": R, "pull_unload_s": R}
_GRIPS = {"grasp": SHARES, "grip_n": R, "grip_load_s": R, "grip_unload_s": R, "reach_lag_s": R, "settle_s": R,
          "lift_s": R, "lift_m": R, "follow_lag_s": R, "sway_amp": R, "sway_hz": R}


@dataclass(frozen=True)
class Family:
    """A task family: its program, parameter spec and whether it may carry tactile coupling.

    ``program(builder, params, t0, end)`` adds one repetition starting at ``t0`` (cyclic
    families) or fills ``[t0, end]`` (whole-session families); ``end`` is the session's last
    usable second.
    """

    name: str
    program: Callable[[ProgramBuilder, Params, float, float], None]
    params: dict[str, Field]
    coupled: bool
    whole_session: bool = False

    @property
    def record_name(self) -> str:
        """Name of the frozen record its parameters are read into (``HandoverParams``)."""
        return "".join(w.capitalize() for w in self.name.split("_")) + "Params"


FAMILIES: dict[str, Family] = {f.name: f for f in (
    Family("handover", handover, {**_HANDOVER, "lift_m": R, "lift_s": R}, coupled=True),
    Family("supported_loading", supported_loading, {
        **REACH, **_HOLD, **_PULL, "press_grasp": SHARES, "lift_m": R, "lift_s": R, "gap_s": R,
        "insert_depth_m": R,
        "materials": F("list", min_len=1, item=F("map", spec={
            "name": F("str"), "peak_n": R, "load_s": R, "hold_s": R, "unload_s": R})),
    }, coupled=True),
    Family("bilateral_lift", bilateral_lift, {
        **REACH, **_GRIPS, "active_load_n": R, "support_load_n": R, "hold_s": R, "regrip_s": R,
        "regrip_overlap": F("range", lo=0.0, hi=1.0),
    }, coupled=True),
    Family("insertion_holder", insertion_holder, {
        **REACH, **_HOLD, **_PULL, **_MISALIGNED, "press_grasp": SHARES, "insert_peak_n": R, "insert_load_s": R,
        "insert_hold_s": R, "insert_unload_s": R, "insert_depth_m": R,
    }, coupled=True),
    Family("rotational_tool", rotational_tool, {
        **REACH, **_HOLD, "tool_grasp": SHARES, "grip_n": R, "grip_load_s": R, "grip_unload_s": R, "strokes": IR,
        "stroke_s": R, "stroke_rad": R, "stroke_peak_n": R, "stroke_gap_s": R, "return_s": R,
        "support_counter_rad": R, "torque_growth": F("float", lo=0.0, hi=2.0), "stroke_shape": SHAPE,
    }, coupled=True),
    Family("transport", transport, {
        **REACH, **_GRIPS, "empty_n": R, "carton_n": R, "load_changes": IR, "carry_m": R, "carry_s": R,
        "load_change_s": R, "active_share": F("float", lo=0.0, hi=1.0),
    }, coupled=True),
    Family("asymmetric_motion", asymmetric_motion, {
        **REACH, "grasp": SHARES, "peak_n": R, "load_s": R, "unload_s": R, "manipulations": IR, "move_m": R,
        "move_rad": R, "move_s": R, "pause_s": R, "mimic_scale": R, "mimic_lag_s": R,
        "brush_rate_hz": F("float", lo=0.0, hi=10.0), "brush_n": R, "brush_s": R, "brush_regions": SHARES,
    }, coupled=False, whole_session=True),
    Family("independent_inserts", independent_inserts, {
        **REACH, **{k: v for k, v in _PULL.items() if k in ("pull_grasp", "pull_peak_n", "pull_hold_s")},
        "press_grasp": SHARES, "peak_n": R, "load_s": R, "hold_s": R, "unload_s": R, "gap_s": R, "pull_delay_s": R,
        "insert_depth_m": R, "start_spread_s": R,
    }, coupled=False, whole_session=True),
    Family("buckle", buckle, {
        **_HANDOVER, **_MISALIGNED, "fasten_peak_n": R, "fasten_load_s": R, "fasten_unload_s": R,
        "brace_fraction": F("float", lo=0.0, hi=2.0), "button_grasp": SHARES, "button_peak_n": R,
        "button_hold_s": R, "separate_m": R, "separate_s": R, "separate_n": R, "separate_shape": SHAPE,
    }, coupled=True),
)}


# ====================================================================== task specs
@dataclass(frozen=True)
class TaskSpec:
    """A validated task: family, parameters and coupling truth.

    ``params``: a frozen record of the family's parameters (``params.reach_m``; ranges as
    ``(lo, hi)`` tuples, grasps as (K,) share vectors, lists as tuples);
    ``coupling[d]`` (K, K) for d in :data:`DIRECTIONS` (target region x source region);
    ``coupling_free[d]`` (K, K) its part that needs no contact; ``lag_s[d]``: (lo, hi) seconds;
    ``carry_roles``: roles holding the object; ``mass_kg``: (lo, hi) object mass (None: the
    config's ``wrist_load.mass_kg``).
    """

    name: str
    family: str
    bvt20: str
    description: str
    params: Params
    coupling: Mapping[str, np.ndarray]
    lag_s: Mapping[str, tuple[float, float]]
    coupling_free: Mapping[str, np.ndarray]
    carry_roles: tuple[str, ...]
    mass_kg: tuple[float, float] | None

    @property
    def coupled(self) -> bool:
        """Whether any cross-hand tactile coupling exists."""
        return any(m.any() for m in self.coupling.values())

    def coupling_lists(self) -> dict[str, list[list[float]]]:
        """JSON-ready coupling matrices."""
        return {d: np.round(m, 6).tolist() for d, m in self.coupling.items()}

    def coupling_free_lists(self) -> dict[str, list[list[float]]]:
        """JSON-ready ``needs_contact: false`` parts of the coupling matrices."""
        return {d: np.round(m, 6).tolist() for d, m in self.coupling_free.items()}


_TASK_SPEC = {
    "name": F("str"), "family": F("choice", choices=tuple(FAMILIES)), "bvt20": F("str"), "description": F("str"),
    "params": F("any_map"), "coupling": F("any_map"),
    "wrist_load": F("map", optional=True, spec={
        "roles": F("list", item=F("choice", choices=ROLES), doc="roles whose contacts carry the object"),
        "mass_kg": F("range", lo=0.0, hi=20.0, optional=True, doc="object mass range (default wrist_load.mass_kg)"),
    }),
}
_BLOCK = F("map", spec={"target": F("list", min_len=1, item=F("str")), "source": F("list", min_len=1, item=F("str")),
                        "gain": F("float", lo=-5.0, hi=5.0),
                        "needs_contact": F("bool", optional=True, default=True,
                                           doc="false: the load reaches the target without prior contact")})
_COUPLING_SPEC = {
    "lag_s": F("map", spec={d: F("range", lo=0.0, hi=2.0) for d in DIRECTIONS}),
    **{d: F("list", item=_BLOCK) for d in DIRECTIONS},
}


def _region_ids(names: list[str], layout: HandLayout, where: str) -> list[int]:
    ids = []
    for n in names:
        if n not in layout.region_names:
            raise ConfigError(f"{where}: unknown region {n!r} (known: {', '.join(layout.region_names)})")
        ids.append(layout.region_names.index(n))
    return ids


def _shares(doc: Mapping[str, float], layout: HandLayout, where: str) -> np.ndarray:
    v = np.zeros(layout.num_regions)
    for k, share in zip(_region_ids(list(doc), layout, where), doc.values(), strict=True):
        v[k] = share
    if v.sum() <= 0:
        raise ConfigError(f"{where}: region shares must not all be zero")
    return v / v.sum()


def _convert(value: Any, f: Field, layout: HandLayout, where: str, name: str = "Params") -> Any:
    """A checked parameter value in its frozen, program-ready form: share maps -> (K,) vectors,
    sections -> records (``name``), lists and ranges -> tuples (recursing through lists and maps)."""
    if f is SHAPE and abs(sum(value) - 1.0) > 1e-6:
        raise ConfigError(f"{where}: fractions {value} must sum to 1 (load, hold, unload)")
    if f is SHARES:
        return _shares(value, layout, where)
    if f.kind == "list" and f.item is not None:
        return tuple(_convert(v, f.item, layout, f"{where}[{i}]", "Item") for i, v in enumerate(value))
    if f.kind == "map":
        return record_type(f.table, name)(**{k: _convert(value[k], sf, layout, f"{where}.{k}")
                                             for k, sf in f.table.items()})
    if f.kind in ("range", "int_range", "vec"):
        return tuple(value)
    return value


def parse_task(doc: Mapping[str, Any], layout: HandLayout, where: str) -> TaskSpec:
    """Validate one ``tasks[i]`` entry (plain or frozen) against its family; raises :class:`ConfigError`."""
    top = check_map(thaw(doc), _TASK_SPEC, where)
    where = f"{where} ({top['name']})"
    fam = FAMILIES[top["family"]]
    spec = F("map", spec=fam.params)
    params = _convert(check(top["params"], spec, f"{where}.params"), spec, layout, f"{where}.params",
                      fam.record_name)
    cp = check_map(top["coupling"], _COUPLING_SPEC, f"{where}.coupling")
    K = layout.num_regions
    mats, free = {}, {}
    for d in DIRECTIONS:
        M, Mf = np.zeros((K, K)), np.zeros((K, K))
        for i, blk in enumerate(cp[d]):
            w = f"{where}.coupling.{d}[{i}]"
            tgt = _region_ids(blk["target"], layout, f"{w}.target")
            src = _region_ids(blk["source"], layout, f"{w}.source")
            M[np.ix_(tgt, src)] += blk["gain"] / len(tgt)
            if not blk["needs_contact"]:
                if blk["gain"] <= 0:
                    raise ConfigError(
                        f"{w}.needs_contact: false needs a reaction block (gain > 0), got gain {blk['gain']}"
                        " (load sharing acts only through a contact)")
                Mf[np.ix_(tgt, src)] += blk["gain"] / len(tgt)
        mats[d], free[d] = M, Mf
        if M.any() and not fam.coupled:
            raise ConfigError(
                f"{where}.coupling.{d}: family {fam.name!r} runs the hands independently; its coupling blocks"
                " must be empty (the ground truth of an uncoupled task is zero)"
            )
    wl = top["wrist_load"] or {}
    roles = tuple(wl.get("roles", ROLES))
    mass = wl.get("mass_kg")
    return TaskSpec(name=top["name"], family=fam.name, bvt20=top["bvt20"], description=top["description"],
                    params=params, coupling=mats, lag_s={d: tuple(v) for d, v in cp["lag_s"].items()},
                    coupling_free=free, carry_roles=roles, mass_kg=None if mass is None else tuple(mass))


def parse_tasks(docs: Sequence[Mapping[str, Any]], layout: HandLayout) -> list[TaskSpec]:
    """Validate the ``tasks`` entries (a config's ``cfg.tasks``; unique names) into :class:`TaskSpec` objects."""
    tasks = [parse_task(d, layout, f"tasks[{i}]") for i, d in enumerate(docs)]
    names = [t.name for t in tasks]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise ConfigError(f"tasks: duplicate task name(s) {dup}")
    return tasks


def build_session_program(task: TaskSpec, b: ProgramBuilder, t_start: float, t_end: float,
                          cycle_gap_s: tuple[float, float]) -> float:
    """Fill ``[t_start, t_end]`` with the task's program; returns the end of the last event.

    Cyclic families repeat while a whole repetition fits (at least one always runs); whole-session
    families are called once with the full span.
    """
    fam = FAMILIES[task.family]
    if fam.whole_session:
        fam.program(b, task.params, t_start, t_end)
        b.check_closed(task.name)
        return b.end
    t, n = t_start, 0
    while True:
        mark = b.checkpoint()
        fam.program(b, task.params, t, t_end)
        b.check_closed(task.name)
        if b.end > t_end and n > 0:
            b.rollback(mark)
            break
        n += 1
        t = b.end + b.dur(cycle_gap_s)
        if t >= t_end:
            break
    return b.end
