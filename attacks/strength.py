"""How much of its budget an attack spends: the comparison behind ``bench perf strength``.

For one trained predictor and the preset's attack subset of the test split, every combination of
optimiser (``projected`` | ``zhang``), feasibility rule (``joined`` | ``history``) and objective
is run with the same budget otherwise, and reported side by side: mean objective gain, the
attacked metric (benign -> attacked), success rate, mean effective deviation (mean over frames of
||adv_hist - hist||, metres), share of scenarios whose best perturbation was scaled down
(theta < 1) and seconds per scenario. ``budget_curve`` runs one configuration at several bounds
(eps), the picture of whether the attack turns a larger budget into a larger error.
"""

from __future__ import annotations

import time
from dataclasses import replace
from typing import Any, Sequence

import numpy as np

from trajrobust.api import ScenarioSet
from trajrobust.evaluate import evaluate_attack
from trajrobust.presets import FEASIBILITY, OPTIMIZERS, AttackBudget
from trajrobust.progress import bar_disabled


def strength_row(predictor: Any, test: ScenarioSet, attack: str, budget: AttackBudget, *, seed: int,
                 batch_size: int, num_scales: int, device: Any, tau_m: float = 0.5) -> dict[str, Any]:
    """One line of the table: ``attack`` under ``budget`` on the budget's seeded test subset."""
    t0 = time.perf_counter()
    out = evaluate_attack(predictor, test, attack, budget, seed=seed, batch_size=batch_size, num_scales=num_scales,
                          device=device, tau_m=tau_m, progress=False)
    rec = out.records
    seconds = time.perf_counter() - t0
    return {
        "attack": attack, "optimizer": budget.optimizer, "feasibility": budget.feasibility,
        "eps_m": float(budget.eps_m), "scenarios": int(len(rec)),
        "objective_gain": float((rec["objective"] - rec["benign_objective"]).mean()),
        "metric_benign": float(rec["attack_metric_benign"].mean()),
        "metric_adv": float(rec["attack_metric_adv"].mean()),
        "success_rate": float(rec["success"].mean()),
        "effective_deviation_m": float(rec["effective_deviation_m"].mean()),
        "max_deviation_m": float(rec["max_deviation_m"].mean()),
        "limited_share": float(rec["limited"].mean()),
        "seconds_per_scenario": seconds / max(len(rec), 1),
    }


def compare_optimisers(predictor: Any, test: ScenarioSet, budget: AttackBudget, attacks: Sequence[str], *,
                       seed: int, batch_size: int, num_scales: int, device: Any,
                       optimizers: Sequence[str] = OPTIMIZERS, rules: Sequence[str] = FEASIBILITY,
                       progress: bool = True) -> list[dict[str, Any]]:
    """Every optimiser x feasibility rule x attack with ``budget`` otherwise unchanged."""
    from tqdm.auto import tqdm

    combos = [(a, o, r) for a in attacks for r in rules for o in optimizers]
    rows = []
    for a, o, r in tqdm(combos, desc="strength", disable=bar_disabled(progress), leave=False):
        rows.append(strength_row(predictor, test, a, replace(budget, optimizer=o, feasibility=r), seed=seed,
                                 batch_size=batch_size, num_scales=num_scales, device=device))
    return rows


def budget_curve(predictor: Any, test: ScenarioSet, budget: AttackBudget, attack: str, eps: Sequence[float], *,
                 seed: int, batch_size: int, num_scales: int, device: Any) -> list[dict[str, Any]]:
    """The attack at each bound in ``eps`` (metres), everything else as ``budget``."""
    return [strength_row(predictor, test, attack, replace(budget, eps_m=float(e)), seed=seed, batch_size=batch_size,
                         num_scales=num_scales, device=device) for e in eps]


def format_table(rows: list[dict[str, Any]]) -> str:
    """The rows as a fixed-width text table."""
    cols = [("attack", "{}"), ("optimizer", "{}"), ("feasibility", "{}"), ("eps_m", "{:.2f}"),
            ("objective_gain", "{:+.3f}"), ("metric_benign", "{:+.3f}"), ("metric_adv", "{:+.3f}"),
            ("success_rate", "{:.2f}"), ("effective_deviation_m", "{:.3f}"), ("limited_share", "{:.2f}"),
            ("seconds_per_scenario", "{:.3f}")]
    head = ["attack", "optimizer", "feasibility", "eps", "obj gain", "metric benign", "metric adv", "success",
            "eff dev m", "theta<1", "s/scen"]
    body = [[fmt.format(r[k]) for k, fmt in cols] for r in rows]
    widths = [max(len(h), *(len(b[i]) for b in body)) if body else len(h) for i, h in enumerate(head)]
    line = lambda cells: "  ".join(c.rjust(w) for c, w in zip(cells, widths))  # noqa: E731
    return "\n".join([line(head), line(["-" * w for w in widths])] + [line(b) for b in body])


def plot_budget_curve(rows: list[dict[str, Any]], path: str) -> None:
    """Attacked metric and effective deviation against the bound, one line per attack."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(9, 3.6))
    for attack in sorted({r["attack"] for r in rows}):
        rr = sorted((r for r in rows if r["attack"] == attack), key=lambda r: r["eps_m"])
        eps = np.array([r["eps_m"] for r in rr])
        ax1.plot(eps, [r["metric_adv"] for r in rr], "o-", label=f"{attack} (attacked)")
        ax1.plot(eps, [r["metric_benign"] for r in rr], ":", color=ax1.lines[-1].get_color())
        ax2.plot(eps, [r["effective_deviation_m"] for r in rr], "o-", label=attack)
    ax2.plot(eps, eps, "k--", lw=0.8, label="the bound")
    ax1.set(xlabel="bound eps (m)", ylabel="attacked metric (m); dotted = benign", title="budget curve")
    ax2.set(xlabel="bound eps (m)", ylabel="mean effective deviation (m)", title="budget spent")
    ax1.legend(fontsize=7)
    ax2.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


__all__ = ["strength_row", "compare_optimisers", "budget_curve", "format_table", "plot_budget_curve"]
