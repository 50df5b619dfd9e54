"""The percentile rule of the physical limits, calibrated against Zhang et al.'s ApolloScape constants.

For each per-frame percentile from p97 to p99.5 (0.1 steps) the rule is applied to the vehicle
tracks of ApolloScape's training split (the adapter's own tracks: runs of consecutive frames of
types 1 and 2, dt 0.5 s) and compared with Zhang's five constants converted to SI units. The
chosen percentile (``trajrobust.datasets.limits.DEFAULT_PERCENTILE``) is the one whose largest
|log(rule / constant)| over the five quantities is smallest. Prints the README's table.

    python scripts/limits_calibration.py --root ../shared/data/apolloscape
"""

from __future__ import annotations

import argparse
from pathlib import Path

import trajrobust  # noqa: F401  (first: it holds the CPU kernels to AVX2 before numpy and torch load)
import numpy as np

from trajrobust.datasets.apolloscape import ZHANG_LIMITS, ApolloScape
from trajrobust.datasets.base import DatasetOptions
from trajrobust.datasets.limits import DEFAULT_PERCENTILE, LIMIT_NAMES, _profile_of_concatenated

UNITS = {"speed": "m/s", "lon_acc": "m/s^2", "lat_acc": "m/s^2", "lon_jerk": "m/s^3", "lat_jerk": "m/s^3"}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--root", type=Path, default=Path("../shared/data/apolloscape"))
    args = ap.parse_args(argv)
    ds = ApolloScape()
    root = ds.root_of(DatasetOptions(root=args.root))
    outcome = ds._parse(root, "train", DatasetOptions(root=root), lanes=False, capped=False)
    dt = {float(d) for d in outcome.dts}
    if dt != {0.5}:
        raise SystemExit(f"expected ApolloScape's 0.5 s step, got {sorted(dt)}")
    prof = _profile_of_concatenated([np.asarray(t, np.float64) for t in outcome.tracks], 0.5)
    zhang = ZHANG_LIMITS.as_dict()
    print(f"ApolloScape train split: {outcome.files_read} files, {len(outcome.tracks)} vehicle tracks, "
          f"{len(prof['speed'])} speed / {len(prof['lat_jerk'])} jerk frames")
    print("\nwhere Zhang's constants sit among the per-frame values:")
    for k in LIMIT_NAMES:
        print(f"  {k:9s} {zhang[k]:8.3f} {UNITS[k]:6s} = p{100 * float(np.mean(prof[k] <= zhang[k])):.1f}")
    scores = []
    for p in np.round(np.arange(97.0, 99.51, 0.1), 1):
        ratio = {k: float(np.percentile(prof[k], p)) / zhang[k] for k in LIMIT_NAMES}
        scores.append((max(abs(np.log(r)) for r in ratio.values()), float(p), ratio))
    best = min(scores)
    print(f"\npercentile with the smallest largest |log ratio|: p{best[1]:g} (the rule's default: p{DEFAULT_PERCENTILE:g})")
    print("\n| quantity | rule (p{:g}) | Zhang's constant | ratio | max rule (old default) | ratio |".format(best[1]))
    print("|---|---|---|---|---|---|")
    for k in LIMIT_NAMES:
        v, mx = float(np.percentile(prof[k], best[1])), float(np.max(prof[k]))
        print(f"| {k} ({UNITS[k]}) | {v:.2f} | {zhang[k]:.3f} | {v / zhang[k]:.2f} | {mx:.1f} | {mx / zhang[k]:.1f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
