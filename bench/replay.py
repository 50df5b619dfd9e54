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
from trajrobust.io import npz_headers
from trajrobust.planning import PlanningRule
from trajrobust.train import batches

REQUIRED = ("scenario_id", "hist", "adv_hist")
HIST_TOL_M = 1e-4  # float32 round trips of city coordinates stay far below this


#: no exported attack comes near this (400 scenarios x 50 frames x 2 x 8 bytes is 320 kB); a file
#: or an array header claiming more is refused before anything is allocated
MAX_REPLAY_BYTES = 1_000_000_000


def load_replay(path: str | Path) -> dict[str, np.ndarray]:
    """The arrays of one exported attack, checked before use (no pickles are ever loaded): a regular
    file of sane size, a zip of .npy arrays whose headers match their bytes, string scenario ids
    without duplicates, finite float histories of one shape. Every error names the file."""
    path = Path(path)
    if path.is_symlink() or not path.is_file():
        raise ValueError(f"{path}: a replay file must be a regular file (bench run --export DIR writes them)")
    if path.stat().st_size > MAX_REPLAY_BYTES:
        raise ValueError(f"{path}: {path.stat().st_size} bytes, more than any exported attack")
    try:
        headers = npz_headers(path, MAX_REPLAY_BYTES)
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    except ValueError as exc:
        raise ValueError(str(exc) if str(exc).startswith(str(path)) else
                         f"{path}: not a bench run --export file ({exc})") from None
    except Exception as exc:  # an empty, truncated or non-zip file: one line, not a traceback
        raise ValueError(f"{path}: not a bench run --export file ({type(exc).__name__}: "
                         f"{(str(exc).splitlines() or [''])[0][:200]})") from None
    missing = [k for k in REQUIRED if k not in arrays]
    if missing:
        raise ValueError(f"{path}: missing array(s) {', '.join(missing)} (write it with bench run --export DIR)")
    ids = arrays["scenario_id"]
    if ids.ndim != 1 or ids.dtype.kind != "U":
        raise ValueError(f"{path}: scenario_id must be a 1-D array of strings, got {ids.dtype} with shape {ids.shape}")
    seen: set[str] = set()
    for sid in ids.tolist():
        if sid in seen:  # one scenario repeated 16 times was counted as n = 16
            raise ValueError(f"{path}: scenario {sid!r} appears more than once")
        seen.add(sid)
    n = len(ids)
    if n == 0:
        raise ValueError(f"{path}: holds no scenarios; there is nothing to replay")
    for k in ("hist", "adv_hist"):
        if arrays[k].dtype.kind != "f":
            raise ValueError(f"{path}: {k} must hold floating-point metres, got dtype {arrays[k].dtype}")
        if arrays[k].shape[:1] != (n,) or arrays[k].ndim != 3 or arrays[k].shape[-1] != 2:
            raise ValueError(f"{path}: {k} has shape {arrays[k].shape}, expected ({n}, T_hist, 2)")
        if not np.isfinite(arrays[k]).all():
            raise ValueError(f"{path}: {k} has non-finite values")
    if arrays["adv_hist"].shape != arrays["hist"].shape:
        raise ValueError(f"{path}: adv_hist has shape {arrays['adv_hist'].shape}, hist {arrays['hist'].shape}")
    del headers
    return arrays


def check_bound(arrays: dict[str, np.ndarray], eps_m: float, source: str) -> None:
    """Every replayed frame within ``eps_m`` of its benign position (the threat model's bound; an
    ``adv_hist`` of hist + 50 m was scored)."""
    dev = np.linalg.norm(arrays["adv_hist"] - arrays["hist"], axis=-1).max(axis=-1)
    over = np.nonzero(dev > eps_m + HIST_TOL_M)[0]
    if len(over):
        k = int(over[np.argmax(dev[over])])
        raise ValueError(f"{source}: scenario {arrays['scenario_id'][k]}'s perturbation moves a frame "
                         f"{dev[k]:.3g} m, beyond the {eps_m:g} m bound ({len(over)} scenario(s) over)")


def check_replays(replays: dict[str, tuple[Path, dict[str, np.ndarray]]], test_set: ScenarioSet, budget: Any,
                  batch_size: int, num_scales: int) -> None:
    """Before any training: each file names a known attack, has the split's history length, holds
    scenarios of this run's test split with their benign histories, stays within the bound, and
    keeps the physical limits wherever its benign trace does (the limits raised to the benign
    trace's own maxima, joined to the future under the joined rule: a perturbation an attack of
    this threat model could have found). Each error names the file and the scenario."""
    from trajrobust.registry import ATTACKS
    from trajrobust.settings import split_scoped

    t_hist = test_set.scenarios[0].hist_xy_m.shape[0] if test_set.scenarios else None
    for name, (path, arrays) in replays.items():
        attack = split_scoped(name)[1]
        if attack not in ATTACKS:
            raise ValueError(f"{path}: the file's name must be an attack's (<attack>.npz, e.g. ade.npz), "
                             f"and {attack!r} is none: {', '.join(ATTACKS.names())}")
        if t_hist is not None and arrays["hist"].shape[1] != t_hist:
            raise ValueError(f"{path}: histories of {arrays['hist'].shape[1]} frames, this run's test split has "
                             f"{t_hist}; replay on the dataset and preset the perturbations were found on")
        check_bound(arrays, budget.eps_m, str(path))
        check_feasible(arrays, test_set, budget, batch_size, num_scales, str(path))


def replayed_subset(arrays: dict[str, np.ndarray], test_set: ScenarioSet,
                    source: str) -> tuple[dict[str, int], np.ndarray, ScenarioSet]:
    """(file row of each scenario id, its index in ``test_set``, the split's scenarios in file order);
    an id the split lacks is an error naming the file."""
    where = {s.scenario_id: i for i, s in enumerate(test_set.scenarios)}
    ids = [str(s) for s in arrays["scenario_id"]]
    unknown = [s for s in ids if s not in where]
    if unknown:
        raise ValueError(f"{source}: scenario {unknown[0]} (and {len(unknown) - 1} more) is not in this run's test "
                         f"split; replay on the dataset and preset the perturbations were found on")
    idx = np.array([where[s] for s in ids])
    sub = ScenarioSet(**{**test_set.__dict__, "scenarios": [test_set.scenarios[i] for i in idx]})
    return {sid: k for k, sid in enumerate(ids)}, idx, sub


def check_feasible(arrays: dict[str, np.ndarray], test_set: ScenarioSet, budget: Any, batch_size: int,
                   num_scales: int, source: str) -> None:
    """No replayed history breaks a physical limit its benign trace keeps (see :func:`check_replays`)."""
    from trajrobust.attacks.feasibility import LIMIT_NAMES, checked_future, raised_limits, violations

    row_of, _, sub = replayed_subset(arrays, test_set, source)
    for _, b in batches(sub, batch_size, num_scales):
        k = [row_of[s] for s in b.scenario_id]
        anchor = b.anchor.double().numpy()[:, None]
        hist = torch.as_tensor(arrays["hist"][k] - anchor, dtype=torch.float64)
        adv = torch.as_tensor(arrays["adv_hist"][k] - anchor, dtype=torch.float64)
        fut = checked_future(b.fut.double(), budget.feasibility)
        lim = raised_limits(hist, b.dt, test_set.limits, fut)
        over = violations(adv, hist, b.dt, float(budget.eps_m) + HIST_TOL_M, lim, fut)
        for name in LIMIT_NAMES:
            excess = over[name] - 1e-6 * lim[:, LIMIT_NAMES.index(name)].abs()
            if bool((excess > 1e-9).any()):
                j = int(torch.argmax(excess))
                raise ValueError(f"{source}: scenario {b.scenario_id[j]}'s replayed history breaks the {name} limit "
                                 f"by {float(over[name][j]):.3g} (its benign trace keeps it): not a perturbation this "
                                 "threat model allows")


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
    row_of, idx, sub = replayed_subset(arrays, test_set, source)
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
