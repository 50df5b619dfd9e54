"""A tiny registered dataset and preset for the tracking, matrix and table tests (not collected).

Importing this module registers the dataset ``tiny-tracking`` (a few straight-line scenarios with a
lane graph, two manoeuvre groups) and the preset ``tiny`` (the smoke preset, smaller still), so a
``bench`` subprocess or a spawned worker that imports it sees both.
"""

from __future__ import annotations

from dataclasses import replace
from typing import Any

import numpy as np

from trajrobust.api import Dataset, DatasetOptions, ScenarioSet, register_dataset
from trajrobust.datasets.limits import limits_from_tracks
from trajrobust.datasets.scenario import LaneGraph, Scenario, dilate_edges
from trajrobust.presets import PRESETS, SMOKE, AttackBudget, TrainConfig

TINY = replace(
    SMOKE, name="tiny", sizes={"train": 16, "val": 8, "test": 8},
    train=TrainConfig(epochs=1, batch_size=8, lr=2e-3, adv_epochs=1, aae_benign_epochs=1),
    eval_attack=AttackBudget(iterations=2, restarts=1, subset=6),
    train_attack=AttackBudget(iterations=1, restarts=1), eval_batch_size=8, torch_threads=1)
PRESETS.setdefault("tiny", TINY)


def fake_scenario(i: int, seed: int) -> Scenario:
    """One vehicle on a straight lane at constant speed, five noisy neighbours (seeded)."""
    rng = np.random.default_rng([seed, i])
    v, h = rng.uniform(5, 15), rng.uniform(-3, 3)
    t = np.arange(50) * 0.1
    curve = rng.uniform(-0.3, 0.3) * t ** 2  # a little lateral drift so the model has something to learn
    xy = np.stack([np.cos(h) * v * t - np.sin(h) * curve, np.sin(h) * v * t + np.cos(h) * curve], -1) + 1000
    xy = xy + rng.normal(0, 0.05, xy.shape)  # measurement noise: it makes the physical limits admit attacks
    nb = xy[None, :20] + rng.normal(0, 10, (5, 1, 2))
    n_lane = 60
    rot = np.array([[np.cos(h), np.sin(h)], [-np.sin(h), np.cos(h)]])
    ctr = np.stack([np.linspace(-60, 60, n_lane), np.zeros(n_lane)], -1) @ rot + xy[19]
    vec = np.diff(np.concatenate([ctr, ctr[-1:] * 2 - ctr[-2:-1]]), axis=0)
    suc = np.stack([np.arange(n_lane - 1), np.arange(1, n_lane)])
    g = LaneGraph(ctr, vec, np.zeros((n_lane, 2)), np.zeros(n_lane), np.zeros(n_lane),
                  dilate_edges(suc[::-1], n_lane, 6), dilate_edges(suc, n_lane, 6),
                  np.zeros((2, 0), np.int64), np.zeros((2, 0), np.int64))
    return Scenario(f"tiny-{seed}-{i}", 0.1, xy[:20], xy[20:], nb, np.ones((5, 20), bool), g,
                    lat_label=i % 3, headway_s=2.0 if i % 2 else float("nan"),
                    diagnostics={"maneuver_group": "straight" if i % 2 else "curve"})


@register_dataset
class TinyTracking(Dataset):
    """Tiny generated dataset for the tracking tests."""

    name = "tiny-tracking"
    version = "1"
    dt_s = 0.1
    t_hist = 20
    t_fut = 30

    def fingerprint(self, split: str, opts: DatasetOptions) -> dict[str, Any]:
        return {"generator": "tiny", "split": split}

    def build(self, split: str, opts: DatasetOptions) -> ScenarioSet:
        n = opts.sizes.get(split) or 8
        seed = {"train": 1, "val": 2, "test": 3}[split]
        scen = [fake_scenario(i, seed) for i in range(n)]
        limits = limits_from_tracks([np.concatenate([s.hist_xy_m, s.fut_xy_m]) for s in scen], [0.1] * n)
        return ScenarioSet(dataset=self.name, split=split, scenarios=scen, limits=limits, dt_s=0.1, t_hist=20,
                           t_fut=30, has_map=True)


_TEMPLATE: list[str] = []


def fresh_store(directory) -> str:
    """A new, empty MLflow sqlite store in ``directory`` (its URI). MLflow's schema migrations take
    seconds on a new database, so they run once per test process and the result is copied."""
    import shutil
    import tempfile
    from pathlib import Path

    from trajrobust import store

    if not _TEMPLATE:
        tmpl = Path(tempfile.mkdtemp(prefix="trajrobust-mlflow-template-")) / "mlflow.db"
        store.client(f"sqlite:///{tmpl}").search_experiments()  # creates and migrates the database
        _TEMPLATE.append(str(tmpl))
    target = Path(directory) / "mlflow.db"
    target.parent.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(_TEMPLATE[0], target)
    return f"sqlite:///{target}"
