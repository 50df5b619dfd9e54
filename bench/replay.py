"""``bench run --replay DIR``: perturbations found on one model, replayed on another (transfer).

``DIR/<attack>.npz`` are the arrays ``bench run --export DIR`` writes (:mod:`trajrobust.export`):
``scenario_id``, ``hist`` and ``adv_hist`` in the dataset's world frame. Each perturbed history is
fed, as it is, to this run's model (through its defense's test-time path) on the same scenarios of
this run's test split, and measured with the same record columns as a white-box attack
(:func:`trajrobust.evaluate.measure_perturbation`). A scenario id missing from the split, or a
benign history that is not the split's (another dataset or preset), is an error naming the file
and the scenario: a transfer number is only meaningful on the same inputs.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import torch

from trajrobust.api import ScenarioSet
from trajrobust.evaluate import AttackOutcome, _groups, measure_perturbation, truth_of
from trajrobust.planning import PlanningRule
from trajrobust.train import batches

REQUIRED = ("scenario_id", "hist", "adv_hist")
HIST_TOL_M = 1e-4  # float32 round trips of city coordinates stay far below this


def load_replay(path: str | Path) -> dict[str, np.ndarray]:
    """The arrays of one exported attack, checked (no pickles are ever loaded)."""
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    except (OSError, ValueError) as exc:
        raise ValueError(f"{path}: not a bench run --export file ({exc})") from None
    missing = [k for k in REQUIRED if k not in arrays]
    if missing:
        raise ValueError(f"{path}: missing array(s) {', '.join(missing)} (write it with bench run --export DIR)")
    n = len(arrays["scenario_id"])
    for k in ("hist", "adv_hist"):
        if arrays[k].shape[:1] != (n,) or arrays[k].ndim != 3 or arrays[k].shape[-1] != 2:
            raise ValueError(f"{path}: {k} has shape {arrays[k].shape}, expected ({n}, T_hist, 2)")
        if not np.isfinite(arrays[k]).all():
            raise ValueError(f"{path}: {k} has non-finite values")
    return arrays


def replay_dir(folder: str | Path) -> dict[str, Path]:
    """attack name -> its file, for every ``<attack>.npz`` in ``folder``."""
    folder = Path(folder)
    files = {p.stem: p for p in sorted(folder.glob("*.npz"))}
    if not files:
        raise FileNotFoundError(f"--replay {folder}: no <attack>.npz files (write them with bench run --export DIR)")
    return files


def replay_attack(predictor: Any, test_set: ScenarioSet, arrays: dict[str, np.ndarray], attack: Any, *,
                  batch_size: int, num_scales: int, device: torch.device | str, tau_m: float = 0.5,
                  planning: PlanningRule | None = None, source: str = "replay") -> AttackOutcome:
    """Records of the exported perturbations of ``attack`` (an Attack instance: its metric and
    success rule) applied to ``predictor`` on ``test_set``."""
    planning = planning or PlanningRule()
    where = {s.scenario_id: i for i, s in enumerate(test_set.scenarios)}
    ids = [str(s) for s in arrays["scenario_id"]]
    unknown = [s for s in ids if s not in where]
    if unknown:
        raise ValueError(f"{source}: scenario {unknown[0]} (and {len(unknown) - 1} more) is not in this run's test "
                         f"split; replay on the dataset and preset the perturbations were found on")
    row_of = {sid: k for k, sid in enumerate(ids)}
    idx = np.array([where[s] for s in ids])
    sub = ScenarioSet(**{**test_set.__dict__, "scenarios": [test_set.scenarios[i] for i in idx]})
    rows, t0 = [], time.time()
    for local, b in batches(sub, batch_size, num_scales, device=device):
        k = [row_of[s] for s in b.scenario_id]
        anchor = b.anchor.cpu().numpy()[:, None]
        hist_world = b.hist.double().cpu().numpy() + anchor
        off = np.abs(arrays["hist"][k] - hist_world).max(axis=(1, 2))
        if (off > HIST_TOL_M).any():
            bad = int(np.argmax(off))
            raise ValueError(f"{source}: scenario {b.scenario_id[bad]}'s benign history differs from this run's by "
                             f"{off[bad]:.3g} m; replay on the dataset and preset the perturbations were found on")
        adv = torch.as_tensor(arrays["adv_hist"][k] - anchor, dtype=b.hist.dtype, device=b.hist.device)
        _, _, measured = measure_perturbation(predictor, b, attack, adv, truth_of(b), tau_m, planning)
        for j, m in zip(local, measured):
            i = int(idx[j])
            rows.append({"scenario_id": test_set.scenarios[i].scenario_id, "index": i,
                         "group": _groups(test_set, [i])[0],
                         "attack": f"replay:{attack.name}", **m, "theta": float("nan"), "limited": False})
    return AttackOutcome(records=pd.DataFrame(rows), seconds=time.time() - t0)
