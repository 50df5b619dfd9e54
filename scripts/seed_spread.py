#!/usr/bin/env python3
"""The seed spread of benign ADE for every defense: mean, standard deviation and coefficient of
variation (std / mean) over the seeds of a run export, one row per (defense, train attack), with
the 5 % target marked.

    python scripts/seed_spread.py results/quick/runs results/apolloscape/runs

A folder made by ``bench tables --export-runs`` (or a results folder's committed ``runs``). Prints a
Markdown table per export; ``--json`` writes the rows too.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import trajrobust  # noqa: F401  (first: it holds the CPU kernels to AVX2 before numpy and torch load)
import numpy as np

from trajrobust.registry import DEFAULT_PREDICTOR
from trajrobust.store import schema as S
from trajrobust.store.source import ExportSource

TARGET_CV = 0.05
CELL = ["dataset", "defense", "train_attack"]


def spread_rows(export: Path) -> list[dict]:
    """One row per (dataset, defense, train attack) of the default predictor: per-seed benign ADE."""
    cells = ExportSource(export).cells(None)
    if "model" in cells.columns:
        cells = cells[cells["model"].fillna(DEFAULT_PREDICTOR) == DEFAULT_PREDICTOR]
    col = S.benign_metric("ade")
    rows = []
    for cell, group in cells.groupby(CELL, sort=True):
        per_seed = {int(s): float(v) for s, v in zip(group["seed"].astype(int), group[col].astype(float))}
        vals = np.array(list(per_seed.values()))
        mean = float(vals.mean())
        std = float(vals.std(ddof=1)) if len(vals) > 1 else float("nan")
        rows.append({"dataset": cell[0], "defense": cell[1], "train_attack": cell[2], "per_seed": per_seed,
                     "mean": mean, "std": std, "cv": std / mean if mean else float("nan")})
    return rows


def markdown(rows: list[dict]) -> str:
    out = ["| dataset | defense | train attack | benign ADE per seed (m) | mean | std | CV | within 5 % |",
           "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        seeds = ", ".join(f"{v:.3f}" for _, v in sorted(r["per_seed"].items()))
        ok = "yes" if r["cv"] <= TARGET_CV else "no"
        out.append(f"| {r['dataset']} | {r['defense']} | {r['train_attack']} | {seeds} | {r['mean']:.3f} | "
                   f"{r['std']:.3f} | {r['cv']:.1%} | {ok} |")
    n_ok = sum(r["cv"] <= TARGET_CV for r in rows)
    out.append(f"\n{n_ok} of {len(rows)} cells within a {TARGET_CV:.0%} coefficient of variation over their seeds")
    return "\n".join(out)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("exports", type=Path, nargs="+")
    ap.add_argument("--json", type=Path, default=None, help="also write every row here")
    args = ap.parse_args()
    everything = []
    for export in args.exports:
        rows = spread_rows(export)
        everything += [{**r, "export": str(export)} for r in rows]
        print(f"## {export}\n\n{markdown(rows)}\n")
    if args.json:
        args.json.write_text(json.dumps(everything, indent=1, sort_keys=True) + "\n")


if __name__ == "__main__":
    main()
