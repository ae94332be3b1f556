"""What one fault-audit case observed (:class:`Outcome`) and the case record (:class:`Case`).

A case module ``cases_<area>.py`` exposes ``CASES: list[Case]``; each case's ``run(workdir)`` sets up
the fault with real parts (a real node over DDS, real files, a real kill), observes what the product
did and returns an :class:`Outcome`. It never asserts: the runner tabulates and the tests assert.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path


@dataclass
class Outcome:
    """What the product did with one fault.

    Attributes:
        handled: refused / dropped / answered with a specific reason, nothing served as right.
        crashed: a process died (or a call raised) where it should have refused and carried on.
        nan_published: non-finite predictions that reached a topic or a caller.
        unverified_served: a model, cache entry or export was served without its check passing.
        data_lost: a complete cache / bag / frame vanished without being counted or kept.
        note: one line: what was seen (the reason given, the counter that moved).
    """

    handled: bool
    crashed: bool = False
    nan_published: int = 0
    unverified_served: bool = False
    data_lost: bool = False
    note: str = ""


@dataclass(frozen=True)
class Case:
    """One scenario: ``area`` (node, inputs, serving, data), a short ``name`` and ``run(workdir) -> Outcome``."""

    area: str
    name: str
    run: Callable[[Path], Outcome]
