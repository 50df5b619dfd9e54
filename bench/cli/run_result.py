"""What ``bench run`` prints when it is done: the benign and attacked tables, what every count in
them means, the train-time attack per epoch, and a replay's transfer table."""

from __future__ import annotations

from typing import Any

from tabulate import tabulate

from trajrobust.cli.run_plan import FEASIBILITY_SAID, OVER_LIMITS_SAID
from trajrobust.settings import PAPER_PINS, split_scoped


def population_lines(result: Any, usable: int | None) -> list[str]:
    """Per evaluation setting, who ``n`` is: how many of the test split's scenarios have a benign
    trace already over the limits, what the setting's ``over_limits`` rule does with them and why."""
    spec = result.spec
    budget = spec.eval_budget if spec is not None else {}
    rules = {"default": budget.get("over_limits", "?"), "paper": PAPER_PINS["over_limits"]}
    feasibility = {"default": budget.get("feasibility", "joined"), "paper": PAPER_PINS["feasibility"]}
    total = f"the test split's {usable}" if usable is not None else "the test split's"
    out = []
    for setting in dict.fromkeys(split_scoped(name)[0] for name in result.attacks):
        a = next(v for k, v in result.attacks.items() if split_scoped(k)[0] == setting)
        over, left = a.get("scenarios_over_limits"), a.get("scenarios_unattacked")
        if over is None:  # a result from before the counts were kept
            continue
        rule = rules.get(setting, "?")
        why = (": under fixed limits no perturbation of them is feasible, so attacking them would only repeat "
               "their benign numbers" if rule == "exclude" else "")
        rest = f" of the other {usable - over}" if left and usable is not None else ""
        out.append(f"{setting} setting: {over} of {total} scenarios have a benign trace "
                   f"({FEASIBILITY_SAID.get(feasibility.get(setting), '?').replace('perturbed', 'real')}) already over "
                   f"the limits ({spec.limits_source if spec else '?'}); over_limits={rule!r}: "
                   f"{OVER_LIMITS_SAID.get(rule, rule)}{why}; n = {a['scenarios']} attacked{rest}")
    return out


def format_replay(replayed: dict[str, dict[str, float]], result: Any) -> str:
    """The transfer table: per replayed attack its own metric benign / replayed, beside this model's
    own white-box attack where the run tested it."""
    from trajrobust.store.schema import TABLE_METRIC

    rows = []
    for name, a in replayed.items():
        m = TABLE_METRIC.get(split_scoped(name)[1], "ade")
        own = result.attacks.get(name)
        nan = float("nan")
        rows.append([name, a["scenarios"], f"{a.get(m + '_benign', nan):.3f} / {a.get(m + '_adv', nan):.3f}",
                     f"{own[m + '_adv']:.3f}" if own and m + "_adv" in own else "—",
                     f"{a.get('success_rate', nan):.2f}"])
    return ("\nReplayed perturbations (transfer; the attack's own metric, benign / replayed, beside this model's "
            "white-box attack)\n" + tabulate(rows, headers=["attack", "n", "metric benign / replayed", "white-box",
                                                          "success"]))


def budget_line(cfg: Any) -> str:
    """What the defense was trained at, where its budget was chosen on validation (docs/BUDGETS.md);
    empty where the defense has none on this dataset."""
    from trajrobust.budgets import budget_for
    from trajrobust.presets import get_preset

    budget = budget_for(get_preset(cfg.preset).defense_budgets, cfg.dataset, cfg.defense)
    if budget.label() == "preset":
        return ""
    mine = f" (your --set/--option win: {', '.join([*cfg.overrides, *map(str, cfg.defense_options)])})" \
        if cfg.overrides or cfg.defense_options else ""
    return (f"training budget of {cfg.defense} on {cfg.dataset} at {cfg.preset}, chosen on validation "
            f"(docs/BUDGETS.md): {budget.label()}{mine}")


def format_result(result: Any, usable: int | None = None) -> str:
    """What a run measured: the model, the benign and attacked tables with what their counts mean
    (``usable``: the test split's scenarios with a future), the train-time attack per epoch."""
    cfg = result.config
    lines = [f"dataset={cfg.dataset} model={cfg.model} defense={cfg.defense} train_attack={result.train_attack} preset={cfg.preset} "
             f"seed={cfg.seed} model_key={result.model_key} parameters={result.num_parameters:,}"]
    budget = budget_line(cfg)
    if budget:
        lines.append(budget)
    rows = []
    for group, m in result.benign.items():
        rows.append([group, m["scenarios"], m["ade"], m["fde"], m["lateral"], m["longitudinal"], m["min_ade"],
                     m["min_fde"], m["miss"], m["cv_ade"], m["ade_over_cv"], m["min_ade_over_cv"]])
    lines.append("\nBenign (test split, top-1 mode; cv = constant-velocity baseline, mean velocity of the last 0.5 s)")
    lines.append(tabulate(rows, headers=["group", "n", "ADE", "FDE", "lat", "lon", "minADE6", "minFDE6", "miss",
                                         "cv ADE", "ADE/cv", "minADE6/cv"], floatfmt=".3f"))
    if result.attacks:
        rows = []
        for name, a in result.attacks.items():
            nan = float("nan")
            pair = lambda m: f"{a.get(m + '_benign', nan):.3f} / {a.get(m + '_adv', nan):.3f}"  # noqa: E731
            rows.append([name, a["scenarios"], pair("ade"), pair("fde"), pair("lateral"), pair("longitudinal"),
                         f"{a.get('success_rate', nan):.2f}", f"{a.get('limited_share', nan):.2f}",
                         f"{a.get('effective_deviation_m', nan):.3f}", f"{a['seconds_per_scenario']:.3f}"])
        lines.append("\nAttacked (seeded subset of the test split; benign / attacked; paper.<attack> = the paper "
                     "setting, Zhang's optimiser and fixed limits; n = scenarios attacked, who they are below; "
                     f"success = share of them moved by more than {cfg.success_tau_m:g} m; theta<1 = share whose "
                     "perturbation was scaled down (by theta) to stay within the bound and the limits; "
                     "mean |theta*delta| = the applied perturbation's mean length per frame, m)")
        # the numbers are formatted here: tabulate's number parsing would print 0.00 as 0 and 1.00 as 1
        lines.append(tabulate(rows, headers=["attack", "n", "ADE", "FDE", "lateral", "longitudinal", "success",
                                             "theta<1", "mean |theta*delta|", "s/scenario"], disable_numparse=True,
                              colalign=("left", "right", *["left"] * 4, *["right"] * 4)))
        lines += population_lines(result, usable)
    adversarial = [r for r in result.training if "train_success_rate" in r]
    if adversarial:
        nan = float("nan")
        rows = [[r["stage"], r["epoch"] + 1, f"{r['train_success_rate']:.2f}", f"{r.get('train_attack_deviation_m', nan):.3f}",
                 f"{r.get('train_attack_added_ade_m', nan):.3f}", f"{r.get('train_attack_objective_gain', nan):.3f}",
                 f"{r.get('train_total', nan):.3f}", f"{r.get('val_ade', nan):.3f}"] for r in adversarial]
        lines.append("\nTrain-time attack (per epoch of this model's adversarial stages; success = share of the "
                     "training batch the attack moved by more than tau; added ADE = top-1 ADE attacked minus benign; "
                     "gain = the attack's own objective attacked minus benign, in its direction)")
        lines.append(tabulate(rows, headers=["stage", "epoch", "success", "mean |theta*delta|", "added ADE (m)",
                                             "gain (m)", "train loss", "val ADE"]))
    lines.append(f"\nwall time {result.wall_seconds:.1f}s (training/loading {result.train_seconds:.1f}s)")
    return "\n".join(lines)
