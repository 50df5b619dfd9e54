"""Cross-predictor transfer: the attacks found on one predictor's original model, replayed on another's.

For each ordered pair of predictors and each of the paper's attacks: the white-box attack on the
source model (its evaluation attack, the test split's seeded subset, the default evaluation
setting), its perturbed histories replayed on the target model (:func:`trajrobust.replay.replay_attack`,
the code behind ``bench run --replay``), and the target's own white-box attack, all in the attack's
own metric on the same scenarios. ``bench transfer`` logs the rows as a ``transfer`` run; ``bench
tables`` renders them as ``table_transfer.md`` / ``.csv`` (:mod:`trajrobust.report.transfer_table`).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any, Callable

from trajrobust.evaluate import evaluate_attack, summarise_attack
from trajrobust.predictor import DefendedPredictor
from trajrobust.registry import ATTACKS
from trajrobust.replay import replay_attack
from trajrobust.runkey import run_key
from trajrobust.runner import PAPER_ATTACKS, Runner
from trajrobust.settings import setting_budget
from trajrobust.store.schema import TABLE_METRIC

#: one row's numbers, all in the attack's own metric (m), on the same scenarios
ROW_VALUES = ("benign", "replayed", "white_box_target", "white_box_source")


@dataclass
class TransferResult:
    rows: list[dict[str, Any]]  # source, target, attack, metric, n, and ROW_VALUES
    model_keys: dict[str, str]  # predictor -> its original model's key
    seconds: float
    attacks: tuple[str, ...] = field(default=PAPER_ATTACKS)


def run_transfer(runners: dict[str, Runner], attacks: tuple[str, ...] = PAPER_ATTACKS,
                 progress: Callable[[str], None] | None = None) -> TransferResult:
    """Every ordered pair of ``runners``' predictors (predictor -> its runner, one dataset, preset
    and seed) under each of ``attacks``."""
    if len(runners) < 2:
        raise ValueError(f"a transfer needs two predictors or more; got {', '.join(runners) or 'none'}")
    t0 = time.time()
    preds, found, keys = {}, {}, {}
    for name, r in runners.items():
        preds[name] = DefendedPredictor(r.model("original", "none"), r.defense("original"))
        keys[name] = run_key(r.spec("original", "none"), scope="model")
        budget = setting_budget(r.preset.eval_attack, r.preset.eval_settings[0])  # the default setting
        for a in attacks:
            if progress:
                progress(f"white-box {a} attack on {name}")
            out = evaluate_attack(preds[name], r.split("test"), a, budget, seed=r.cfg.seed,
                                  batch_size=r.preset.eval_batch_size, num_scales=r.preset.model.num_scales,
                                  device=r.device, tau_m=r.cfg.success_tau_m, planning=r.preset.planning,
                                  progress=False)
            found[name, a] = (out.arrays, summarise_attack(out.records, a, out.seconds))
    rows = []
    for src in runners:
        for dst, r in runners.items():
            if src == dst:
                continue
            for a in attacks:
                if progress:
                    progress(f"{a} attack of {src} replayed on {dst}")
                metric = TABLE_METRIC[a]
                arrays, own_src = found[src, a]
                rep = replay_attack(preds[dst], r.split("test"), arrays, ATTACKS.get(a)(),
                                    batch_size=r.preset.eval_batch_size, num_scales=r.preset.model.num_scales,
                                    device=r.device, tau_m=r.cfg.success_tau_m, planning=r.preset.planning,
                                    source=f"{src}/{a}")
                got = summarise_attack(rep.records, a, rep.seconds)
                rows.append({"source": src, "target": dst, "attack": a, "metric": metric, "n": int(len(arrays["hist"])),
                             "benign": float(got[f"{metric}_benign"]), "replayed": float(got[f"{metric}_adv"]),
                             "white_box_target": float(found[dst, a][1][f"{metric}_adv"]),
                             "white_box_source": float(own_src[f"{metric}_adv"])})
    return TransferResult(rows, keys, time.time() - t0, tuple(attacks))
