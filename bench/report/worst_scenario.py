"""Per leaderboard entry, the attacked scenario that hurts the defense most, drawn as Figure 2 is.

Chosen among the exported handful (:data:`schema.EXPORT_SCENARIOS` scenarios, the same seeded
choice for every defense, so every entry is judged on the same scenarios) of the entry's first
seed, under each of the paper's three attacks, for the model trained under the ADE attack where
the defense trains under one (``bench run``'s default): the (attack, scenario) whose attack adds
the most top-1 ADE against the ground truth. The picture sits beside the card
(``leaderboard/<dataset>/<preset>/<defense>.png``) and the card says which scenario it is.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from trajrobust.report.cards import entry_dir, entry_model, safe_name
from trajrobust.report.data import ATTACKS3, ReportData
from trajrobust.report.figures import _plt, _save, draw_attack

TRAIN_ATTACK = "ade"  # the model shown for defenses trained under an attack


def _train_attack(data: ReportData, defense: str) -> str:
    return TRAIN_ATTACK if data.facts.uses_train_attack(defense) else "none"


def worst_runs(data: ReportData, defenses: dict[str, list[str]]) -> list[tuple[str, str]]:
    """The (run id, attack) pairs whose exports the pictures read (``defenses``: dataset -> names)."""
    out = []
    for ds, names in defenses.items():
        seeds = data.seeds(ds)
        for d in names:
            for a in ATTACKS3:
                run = data.run_for(ds, d, _train_attack(data, d), seeds[0], a) if seeds else None
                if run is not None:
                    out.append((run, a))
    return out


def added_ade(arrays: dict[str, np.ndarray]) -> np.ndarray:
    """Per exported scenario: attacked minus benign top-1 ADE against the ground truth (m)."""
    def ade(pred: np.ndarray) -> np.ndarray:
        return np.linalg.norm(pred - arrays["fut"], axis=-1).mean(-1)
    return ade(arrays["pred_adv"]) - ade(arrays["pred_benign"])


def worst_scenario(data: ReportData, ds: str, defense: str) -> dict[str, Any] | None:
    """The entry's worst exported scenario (attack, ids, added ADE) or None without exports."""
    seeds = data.seeds(ds)
    if not seeds:
        return None
    best: tuple[float, str, str] | None = None
    found: dict[str, Any] | None = None
    for a in ATTACKS3:
        run = data.run_for(ds, defense, _train_attack(data, defense), seeds[0], a)
        arrays = data.source.export(run, a) if run is not None else None
        if not arrays or len(arrays.get("scenario_id", [])) == 0:
            continue
        gain = added_ade(arrays)
        for k in range(len(gain)):
            key = (-float(gain[k]), a, str(arrays["scenario_id"][k]))  # ties: attack, then scenario id
            if best is None or key < best:
                best = key
                dev = np.linalg.norm(arrays["adv_hist"][k] - arrays["hist"][k], axis=-1)
                found = {"attack": a, "train_attack": _train_attack(data, defense), "seed": int(seeds[0]), "run_id": str(run),
                         "scenario_id": str(arrays["scenario_id"][k]), "added_ade_m": round(float(gain[k]), 6),
                         "deviation_mean_m": round(float(dev.mean()), 6), "among": int(len(gain))}
    return found


def figure_path(out: Path, entry: dict[str, Any]) -> Path:
    return entry_dir(out, entry["dataset"], entry["preset"], entry_model(entry)) / f"{safe_name(entry['defense'], 'defense')}.png"


def write_worst_figures(data: ReportData, entries: list[dict[str, Any]], out: str | Path) -> list[Path]:
    """One PNG per entry with a ``worst_scenario`` (beside its card); returns the paths."""

    plt = _plt()
    paths = []
    for e in entries:
        w = e.get("worst_scenario")
        if not w:
            continue
        arrays = data.source.export(w["run_id"], w["attack"])
        k = [str(s) for s in arrays["scenario_id"]].index(w["scenario_id"])
        fig, (top, bottom) = plt.subplots(2, 1, figsize=(5.2, 8.2))
        draw_attack(top, bottom, arrays, k)
        trained = f", trained under the {w['train_attack']} attack" if w["train_attack"] != "none" else ""
        top.set_title(f"{data.facts.label(e['defense'])}{trained}: {w['attack']} attack, history",
                      fontsize=9)
        bottom.set_title(f"predictions: the attack adds {w['added_ade_m']:.2f} m of ADE (worst of {w['among']} "
                         f"exported, seed {w['seed']})", fontsize=9)
        bottom.legend(fontsize=7, loc="best")
        fig.tight_layout()
        path = figure_path(Path(out), e)
        _save(fig, path)
        plt.close(fig)
        paths.append(path)
    return paths
