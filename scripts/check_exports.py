"""Check every exported perturbation of a run export against its run's own limits, independently.

    python scripts/check_exports.py results/quick/runs

For each (run, attack) array set in ``exports.npz``: every perturbed history must stay within the
run's bound and, joined to the real future (the joined rule), within the run's limits (from the
run's logged spec, ``configs.json``), checked with Zhang's ``get_metrics``
(:mod:`trajrobust.attacks.reference_check`). Prints one line per setting and exits 1 on any failure.
"""

from __future__ import annotations

import json
import sys
from collections import Counter
from pathlib import Path

import trajrobust  # noqa: F401  (first: it holds the CPU kernels to AVX2 before numpy and torch load)
import numpy as np

from trajrobust.attacks.reference_check import violations
from trajrobust.settings import split_scoped


def main(argv: list[str] | None = None) -> int:
    folder = Path((argv or sys.argv[1:] or ["results/quick/runs"])[0])
    configs = json.loads((folder / "configs.json").read_text())
    moved, kept, bad = Counter(), Counter(), []
    with np.load(folder / "exports.npz", allow_pickle=False) as z:
        groups = sorted({k.rsplit("/", 1)[0] for k in z.files})
        for group in groups:
            run_id, attack = group.split("/", 1)
            spec = (configs.get(run_id) or {}).get("spec") or {}
            budget = spec.get("eval_budget") or {}
            setting = split_scoped(attack)[0]
            joined = budget.get("feasibility", "joined") == "joined"
            hist, adv, fut = z[f"{group}/hist"], z[f"{group}/adv_hist"], z[f"{group}/fut"]
            dt = float(z[f"{group}/dt"])
            for k in range(len(hist)):
                if not np.any(adv[k] - hist[k]):
                    kept[setting] += 1
                    continue
                moved[setting] += 1
                problems = violations(hist[k], adv[k], fut[k] if joined else None, dt, spec["limits"],
                                      float(budget.get("eps_m", 1.0)))
                if problems:
                    bad.append(f"{group} scenario {k}: {'; '.join(problems)}")
    for setting in sorted(set(moved) | set(kept)):
        print(f"{setting}: {moved[setting]} perturbed histories pass the bound and the run's limits "
              f"(joined, Zhang's get_metrics); {kept[setting]} kept benign")
    for line in bad:
        print(f"FAIL {line}", file=sys.stderr)
    return 1 if bad else 0


if __name__ == "__main__":
    raise SystemExit(main())
