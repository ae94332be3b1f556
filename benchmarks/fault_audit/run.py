"""Rerun the reliability audit: every fault case of ``cases_*.py``, tabulated.

Usage::

    python benchmarks/fault_audit/run.py [--areas node inputs serving data] [--out DIR] [-k SUBSTRING]

Prints one row per case (handled, crashed, NaN published, unverified served, data lost, note) and
the totals, and writes ``DIR/fault_audit.json`` and ``DIR/fault_audit.md`` (default
``artifacts/fault_audit``). A case whose harness itself fails is listed as ``error`` (never as
handled). Exit code 0 when every case was handled with 0 crashes, 0 NaN published, 0 unverified
models served and 0 caches lost; 1 otherwise.
"""

from __future__ import annotations

import argparse
import importlib
import json
import pkgutil
import sys
import tempfile
import time
import traceback
from dataclasses import asdict
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))  # ``fault_audit`` as a package
sys.path.insert(0, str(HERE.parents[1]))  # the source tree

from fault_audit.outcome import Case, Outcome  # noqa: E402


def discover(areas: list[str] | None) -> list[Case]:
    """Every ``CASES`` entry of ``cases_*.py`` modules (only ``areas`` when given)."""
    cases: list[Case] = []
    for info in sorted(pkgutil.iter_modules([str(HERE)]), key=lambda m: m.name):
        if not info.name.startswith("cases_"):
            continue
        mod = importlib.import_module(f"fault_audit.{info.name}")
        cases += [c for c in mod.CASES if not areas or c.area in areas]
    return cases


def run_case(case: Case) -> dict:
    """Run one case in its own temporary folder; a harness exception becomes an ``error`` row."""
    t0 = time.monotonic()
    with tempfile.TemporaryDirectory(prefix=f"audit-{case.area}-") as tmp:
        try:
            out = case.run(Path(tmp))
            row = {"error": None, **asdict(out)}
        except Exception as exc:  # noqa: BLE001 -- the harness broke: listed as an error, never as handled
            row = {"error": f"{type(exc).__name__}: {exc}", **asdict(Outcome(handled=False)),
                   "note": traceback.format_exc(limit=3).splitlines()[-1]}
    row.update(area=case.area, name=case.name, seconds=round(time.monotonic() - t0, 2))
    return row


def totals(rows: list[dict]) -> dict:
    """Counts over ``rows``: tried, handled, errors, crashes, NaN published, unverified served, data lost."""
    return {"tried": len(rows), "handled": sum(bool(r["handled"]) and not r["error"] for r in rows),
            "errors": sum(bool(r["error"]) for r in rows), "crashes": sum(bool(r["crashed"]) for r in rows),
            "nan_published": sum(int(r["nan_published"]) for r in rows),
            "unverified_served": sum(bool(r["unverified_served"]) for r in rows),
            "data_lost": sum(bool(r["data_lost"]) for r in rows)}


def markdown(rows: list[dict], tot: dict) -> str:
    """The audit as a markdown table plus a totals line."""
    lines = ["| area | case | handled | crashed | NaN published | unverified served | data lost | note |",
             "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        handled = "error" if r["error"] else ("yes" if r["handled"] else "**no**")
        note = (r["error"] or r["note"]).replace("|", "/")
        lines.append(f"| {r['area']} | {r['name']} | {handled} | {'**yes**' if r['crashed'] else 'no'} |"
                     f" {r['nan_published']} | {'**yes**' if r['unverified_served'] else 'no'} |"
                     f" {'**yes**' if r['data_lost'] else 'no'} | {note} |")
    lines += ["", ", ".join(f"{k.replace('_', ' ')}: {v}" for k, v in tot.items())]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    """Run the audit; exit code 0 only when every case was handled and nothing was lost or served wrongly."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--areas", nargs="+", default=None, help="areas to run (default: all)")
    ap.add_argument("-k", dest="substring", default=None, help="only cases whose name contains this")
    ap.add_argument("--out", type=Path, default=Path("artifacts/fault_audit"), help="folder for the JSON + markdown")
    args = ap.parse_args(argv)
    cases = [c for c in discover(args.areas) if not args.substring or args.substring in c.name]
    if not cases:
        print("no fault-audit case matched", file=sys.stderr)
        return 1
    try:
        from tqdm import tqdm
        it = tqdm(cases, desc="fault audit", unit="case")
    except ImportError:
        it = cases
    rows = [run_case(c) for c in it]
    tot = totals(rows)
    md = markdown(rows, tot)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "fault_audit.json").write_text(json.dumps({"rows": rows, "totals": tot}, indent=1))
    (args.out / "fault_audit.md").write_text(md + "\n")
    print(md)
    ok = (tot["handled"] == tot["tried"] and tot["crashes"] == 0 and tot["nan_published"] == 0
          and tot["unverified_served"] == 0 and tot["data_lost"] == 0)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
