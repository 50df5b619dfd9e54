"""How far a quick seed moves when it is regenerated on another CPU, beside the seed-to-seed spread.

    # 1. one seed regenerated under an emulated CPU (its own cache and store), then exported:
    ATEN_CPU_CAPABILITY=default NPY_DISABLE_CPU_FEATURES=X86_V3 OPENBLAS_CORETYPE=Sandybridge \\
      TRAJROBUST_CACHE=/tmp/x/cache MLFLOW_TRACKING_URI=sqlite:////tmp/x/mlflow.db \\
      bench matrix --preset quick --seeds 0
    MLFLOW_TRACKING_URI=sqlite:////tmp/x/mlflow.db bench tables --out /tmp/x/out --preset quick --export-runs
    # 2. the numbers, cell by cell, against the committed seed:
    python scripts/cross_cpu_spread.py --reference results/quick/runs --other /tmp/x/out/runs --seed 0

For every cell of the seed (defense, train attack) and each table number (benign ADE, each attack's
own metric): the committed value, the regenerated one, their difference, and the standard
deviation of that number over the committed seeds; then the medians and the largest ratio. Whether
the model keys agree is printed first (they must: the key comes from what was asked for).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import trajrobust  # noqa: F401  (first: it holds the CPU kernels to AVX2 before numpy and torch load)
import numpy as np

from trajrobust.registry import DEFAULT_PREDICTOR
from trajrobust.store import schema as S
from trajrobust.store.source import ExportSource

NUMBERS = {"benign ADE": S.benign_metric("ade"), "ADE attack: ADE": S.table_value_metric("ade"),
           "lateral attack: lateral": S.table_value_metric("lateral"),
           "longitudinal attack: longitudinal": S.table_value_metric("longitudinal")}
CELL = ["dataset", "defense", "train_attack"]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--reference", type=Path, required=True, help="the committed export (all seeds)")
    ap.add_argument("--other", type=Path, required=True, help="the export of the seed regenerated elsewhere")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    ref, other = ExportSource(args.reference).cells(None), ExportSource(args.other).cells(None)
    ref = ref[ref["model"].fillna(DEFAULT_PREDICTOR) == DEFAULT_PREDICTOR] if "model" in ref.columns else ref
    mine = ref[ref["seed"].astype(int) == args.seed].set_index(CELL)
    theirs = other[other["seed"].astype(int) == args.seed].set_index(CELL)
    common = mine.index.intersection(theirs.index)
    same_keys = int((mine.loc[common, "model_key"].astype(str) == theirs.loc[common, "model_key"].astype(str)).sum())
    print(f"{len(common)} cells of seed {args.seed} in both; model keys equal in {same_keys}")
    rows, ratios = [], []
    for cell in sorted(common):
        seeds = ref[(ref[CELL] == list(cell)).all(axis=1)]
        for label, col in NUMBERS.items():
            a, b = float(mine.loc[cell, col]), float(theirs.loc[cell, col])
            spread = float(seeds[col].astype(float).std(ddof=1)) if len(seeds) > 1 else float("nan")
            ratio = abs(a - b) / spread if spread > 0 else float("nan")
            ratios.append(ratio)
            rows.append((f"{cell[1]}/{cell[2]}", label, a, b, abs(a - b), spread, ratio))
    print("\n| cell | number | committed | regenerated | abs. difference | seed std | ratio |")
    print("|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r[0]} | {r[1]} | {r[2]:.3f} | {r[3]:.3f} | {r[4]:.3f} | {r[5]:.3f} | {r[6]:.2f} |")
    diffs = np.array([r[4] for r in rows])
    spreads = np.array([r[5] for r in rows])
    ok = np.isfinite(ratios)
    print(f"\n{len(rows)} numbers: median |difference| {np.median(diffs):.3f} m (max {diffs.max():.3f}), "
          f"median seed std {np.nanmedian(spreads):.3f} m; |difference| / seed std: median "
          f"{np.nanmedian(np.array(ratios)[ok]):.2f}, max {np.nanmax(np.array(ratios)[ok]):.2f}, "
          f"above 1 for {int((np.array(ratios)[ok] > 1).sum())} of {int(ok.sum())}")


if __name__ == "__main__":
    main()
