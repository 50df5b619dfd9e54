"""``bench run``: train (or load) one defense's model and evaluate it under the test attacks.

    bench run --defense ssat --train-attack ade --test-attack all
    bench run --model trajectron --replay out/arrays     # replay another model's --export perturbations
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from tabulate import tabulate

from trajrobust.cli.args import add_common_options, add_run_options, run_config_from_args


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("run", help="train (or load) a defense's model and evaluate it under attacks")
    add_run_options(p)
    add_common_options(p)
    p.set_defaults(func=cmd_run)


def cmd_run(args: argparse.Namespace) -> int:
    from trajrobust.registry import DATASETS, DEFENSES
    from trajrobust.runner import Runner

    DATASETS.entry(args.dataset)
    DEFENSES.entry(args.defense)
    cfg = run_config_from_args(args)
    runner = Runner(cfg)
    replays = None
    if getattr(args, "replay", None) is not None:  # a bad replay folder fails now, not after the training
        from trajrobust.replay import check_replays, load_replay, replay_dir

        replays = {name: (path, load_replay(path)) for name, path in replay_dir(args.replay).items()}
        check_replays(replays, runner.split("test"), runner.preset.eval_attack, runner.preset.eval_batch_size,
                      runner.preset.model.num_scales)
    store = None
    if not args.no_track:
        try:
            from trajrobust import store
        except ImportError:  # mlflow not installed: the run is only printed
            store = None
    # the run is created before the work, so MLflow shows its real start time and duration
    run_id = store.begin_run(runner, args.tracking_uri, list(cfg.test_attacks)) if store is not None else None
    if run_id is None:
        result = runner.run()
    else:  # alive to a matrix while it works; FINISHED with its result or FAILED with the error
        result = store.track_cell(store.resolve_uri(args.tracking_uri), run_id, runner, runner.run)
    print(format_result(result))
    if getattr(args, "replay", None) is not None:
        print(format_replay(replay_all(runner, result, args.replay, replays), result))
    if cfg.export_dir is not None:
        from trajrobust.export import write_exports

        for path in write_exports(result, cfg.export_dir):
            print(f"wrote {path}")
    if run_id is not None:
        print(f"tracked in {args.tracking_uri} (run {run_id})")
    return 0


def replay_all(runner: Any, result: Any, folder: Path,
               loaded: dict[str, tuple[Path, dict[str, Any]]] | None = None) -> dict[str, dict[str, float]]:
    """Every ``<attack>.npz`` of ``folder`` replayed on the run's model: attack -> summary
    (``loaded``: name -> (path, arrays) already read and checked, as ``cmd_run`` does before training)."""
    from trajrobust.evaluate import summarise_attack
    from trajrobust.predictor import DefendedPredictor
    from trajrobust.registry import ATTACKS
    from trajrobust.replay import check_replays, load_replay, replay_attack, replay_dir

    defense = result.spec.defense if result.spec else runner.cfg.defense
    predictor = DefendedPredictor(runner.model(defense, result.train_attack), runner.defense(defense))
    out = {}
    from trajrobust.settings import split_scoped

    if loaded is None:
        loaded = {name: (path, load_replay(path)) for name, path in replay_dir(folder).items()}
        check_replays(loaded, runner.split("test"), runner.preset.eval_attack, runner.preset.eval_batch_size,
                      runner.preset.model.num_scales)
    for name, (path, arrays) in loaded.items():
        # the file's name is the attack's (its metric and success rule), after the setting that found
        # it: paper.lateral.npz holds the paper setting's lateral perturbations
        attack = ATTACKS.get(split_scoped(name)[1])()
        rep = replay_attack(predictor, runner.split("test"), arrays, attack,
                            batch_size=runner.preset.eval_batch_size, num_scales=runner.preset.model.num_scales,
                            device=runner.device, tau_m=runner.cfg.success_tau_m, planning=runner.preset.planning,
                            source=str(path))
        out[name] = summarise_attack(rep.records, name, rep.seconds, runner.preset.planning)
    return out


def format_replay(replayed: dict[str, dict[str, float]], result: Any) -> str:
    """The transfer table: per replayed attack its own metric benign / replayed, beside this model's
    own white-box attack where the run tested it."""
    from trajrobust.settings import split_scoped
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


def budget_line(cfg) -> str:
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


def format_result(result) -> str:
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
            over = f"{a.get('scenarios_over_limits', '—')} / {a.get('scenarios_unattacked', '—')}"
            nan = float("nan")
            pair = lambda m: f"{a.get(m + '_benign', nan):.3f} / {a.get(m + '_adv', nan):.3f}"  # noqa: E731
            rows.append([name, a["scenarios"], over, pair("ade"), pair("fde"), pair("lateral"), pair("longitudinal"),
                         f"{a.get('success_rate', nan):.2f}", f"{a.get('limited_share', nan):.2f}",
                         f"{a.get('effective_deviation_m', nan):.3f}", f"{a['seconds_per_scenario']:.3f}"])
        budget = result.spec.eval_budget if result.spec is not None else {}
        lines.append(f"\nAttacked (seeded subset of the test split; benign / attacked; paper.<attack> = the paper "
                     f"setting, Zhang's optimiser and fixed limits; n = scenarios attacked; over / unattacked = of "
                     f"the test split, benign traces already over the limits / left out of the draw under over_limits="
                     f"{budget.get('over_limits', '?')!r}; limits: {result.spec.limits_source if result.spec else '?'})")
        lines.append(tabulate(rows, headers=["attack", "n", "over / unattacked", "ADE", "FDE", "lateral", "longitudinal", "success",
                                             "theta<1", "mean |theta*delta|", "s/scenario"]))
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
