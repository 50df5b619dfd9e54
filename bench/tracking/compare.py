"""Compare regenerated results with committed ones (CI): every table, figure and leaderboard file
must exist and be well formed, and every number in the CSVs must agree within a tolerance.

    python -m trajrobust.tracking.compare results/smoke /tmp/out --tol 1e-3

Provenance (``meta.json``, the line under each Markdown table) is not compared.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import sys
from pathlib import Path

REQUIRED = [*(f"table{i}.{ext}" for i in range(1, 6) for ext in ("md", "tex", "csv")),
            "fig2.png", "fig2.csv", "fig3.png", "fig3.csv", "leaderboard.md", "leaderboard.html", "meta.json",
            "paper_reference.md"]
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def _cells(path: Path) -> list[list[str]]:
    with path.open(newline="") as f:
        return [row for row in csv.reader(f)]


def _num(s: str) -> float | None:
    try:
        return float(s)
    except ValueError:
        return None


def compare_dirs(expected: Path, actual: Path, tol: float) -> list[str]:
    """Problems found (empty = the same)."""
    problems = []
    for name in REQUIRED:
        p = actual / name
        if not p.exists() or p.stat().st_size == 0:
            problems.append(f"{name}: missing or empty in {actual}")
        elif name.endswith(".png") and p.read_bytes()[:8] != PNG_MAGIC:
            problems.append(f"{name}: not a PNG file")
        elif name.endswith(".json"):
            try:
                json.loads(p.read_text())
            except json.JSONDecodeError as exc:
                problems.append(f"{name}: malformed JSON ({exc})")
    for exp in sorted(expected.glob("*.csv")):
        act = actual / exp.name
        if not act.exists():
            problems.append(f"{exp.name}: committed but not regenerated")
            continue
        a_rows, e_rows = _cells(act), _cells(exp)
        if len(a_rows) != len(e_rows):
            problems.append(f"{exp.name}: {len(a_rows)} rows regenerated, {len(e_rows)} committed")
            continue
        for r, (ea, aa) in enumerate(zip(e_rows, a_rows), start=1):
            if len(ea) != len(aa):
                problems.append(f"{exp.name} row {r}: {len(aa)} columns regenerated, {len(ea)} committed")
                continue
            for c, (ev, av) in enumerate(zip(ea, aa), start=1):
                en, an = _num(ev), _num(av)
                if en is None or an is None:
                    if ev != av:
                        problems.append(f"{exp.name} row {r} col {c}: {av!r} regenerated, {ev!r} committed")
                elif not (math.isnan(en) and math.isnan(an)) and abs(en - an) > tol:
                    problems.append(f"{exp.name} row {r} col {c}: {an} regenerated, {en} committed "
                                    f"(|diff| {abs(en - an):.3g} > {tol})")
    return problems


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("expected", type=Path)
    p.add_argument("actual", type=Path)
    p.add_argument("--tol", type=float, default=1e-3)
    args = p.parse_args(argv)
    problems = compare_dirs(args.expected, args.actual, args.tol)
    for line in problems:
        print(f"results differ: {line}", file=sys.stderr)
    if not problems:
        n = len(list(args.expected.glob("*.csv")))
        print(f"results match: {n} CSV files within {args.tol:g}; all tables, figures and the leaderboard present")
    return 1 if problems else 0


if __name__ == "__main__":
    sys.exit(main())
