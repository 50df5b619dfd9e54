"""``bench perf attack``: the batched attack against the one-scenario-at-a-time reference.
``bench perf strength``: how much of its budget each optimiser x feasibility rule spends.

Same trained model (the preset's ``original`` model, trained or loaded from the cache), same
scenarios, same settings; the figures come from ``trajrobust.attacks.perf.benchmark_attack`` and
``trajrobust.attacks.strength``.
"""

from __future__ import annotations

import argparse
import json

from trajrobust.cli.args import add_common_options
from trajrobust.registry import DEFAULT_PREDICTOR


def _model_args(p: argparse.ArgumentParser) -> None:
    """What both benchmarks need to find the trained model: preset, dataset, seed; and --json."""
    p.add_argument("--preset", default="quick", choices=["smoke", "quick", "real", "paper"])
    p.add_argument("--dataset", default="synthetic")
    p.add_argument("--model", default=DEFAULT_PREDICTOR, help="the predictor (bench list models)")
    p.add_argument("--root", default=None)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", action="store_true", help="print one JSON object")
    add_common_options(p)


def add_perf_parsers(perf_sub: argparse._SubParsersAction) -> None:
    """``perf attack`` and ``perf strength`` on the ``perf`` command's subparsers."""
    add_perf_attack_parser(perf_sub)
    add_perf_strength_parser(perf_sub)


def add_perf_attack_parser(perf_sub: argparse._SubParsersAction) -> None:
    p = perf_sub.add_parser("attack", help="batched vs reference (one scenario at a time) attack speed")
    p.add_argument("--attack", default="ade")
    p.add_argument("--scenarios", type=int, default=None, help="how many test scenarios (default: the eval batch)")
    p.add_argument("--repeats", type=int, default=3)
    _model_args(p)
    p.set_defaults(func=cmd_perf_attack)


def cmd_perf_attack(args: argparse.Namespace) -> int:
    from trajrobust.attacks.perf import benchmark_attack
    from trajrobust.batch import collate
    from trajrobust.predictor import DefendedPredictor
    from trajrobust.registry import ATTACKS, DEFENSES
    from trajrobust.runner import RunConfig, Runner

    runner = Runner(RunConfig(dataset=args.dataset, root=args.root, model=args.model, preset=args.preset, seed=args.seed,
                              device=args.device, cache_dir=args.cache_dir, progress=not args.json))
    model = runner.model("original", "none")
    test = runner.split("test")
    n = args.scenarios or runner.preset.eval_batch_size
    scen = [s for s in test.scenarios if s.has_future][:n]
    batch = collate(scen, num_scales=runner.preset.model.num_scales).to(runner.device)
    predictor = DefendedPredictor(model, DEFENSES.get("original")())
    res = benchmark_attack(predictor, batch, ATTACKS.get(args.attack)(), runner.preset.eval_attack, test.limits,
                           seed=args.seed, repeats=args.repeats)
    if args.json:
        print(json.dumps(res))
    else:
        for k, v in res.items():
            print(f"{k:>28}: {v:.4g}" if isinstance(v, float) else f"{k:>28}: {v}")
    return 0


def add_perf_strength_parser(perf_sub: argparse._SubParsersAction) -> None:
    p = perf_sub.add_parser("strength", help="attack strength: optimiser x feasibility rule x objective, "
                                             "and a budget curve")
    p.add_argument("--defense", default="original", help="whose trained model (trained under --train-attack)")
    p.add_argument("--train-attack", default="ade")
    p.add_argument("--split", default="test", choices=["val", "test"], help="val to choose settings, test to report")
    p.add_argument("--attack", default="all", help="NAME[,NAME...] | all (the paper's three)")
    p.add_argument("--budget", default="eval_attack", choices=["eval_attack", "train_attack"])
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="FIELD=VALUE",
                   help="override a preset field, e.g. --set eval_attack.iterations=40")
    p.add_argument("--eps", default=None, help="comma list of bounds (m) for a budget curve of the default "
                                               "optimiser, e.g. 0.25,0.5,1,2")
    p.add_argument("--plot", default=None, help="write the budget curve here (PNG)")
    _model_args(p)
    p.set_defaults(func=cmd_perf_strength)


def cmd_perf_strength(args: argparse.Namespace) -> int:
    from trajrobust.attacks.strength import budget_curve, compare_optimisers, format_table, plot_budget_curve
    from trajrobust.predictor import DefendedPredictor
    from trajrobust.runner import RunConfig, Runner, parse_test_attacks

    runner = Runner(RunConfig(dataset=args.dataset, root=args.root, model=args.model, preset=args.preset,
                              seed=args.seed, device=args.device, cache_dir=args.cache_dir, progress=not args.json,
                              overrides=list(args.overrides)))
    model = runner.model(args.defense, args.train_attack)
    predictor = DefendedPredictor(model, runner.defense(args.defense))
    data = runner.split(args.split)
    budget = getattr(runner.preset, args.budget)
    attacks = parse_test_attacks(args.attack, "--attack")
    ev = dict(seed=args.seed, batch_size=runner.preset.eval_batch_size, num_scales=runner.preset.model.num_scales,
              device=runner.device)
    rows = compare_optimisers(predictor, data, budget, attacks, progress=not args.json, **ev)
    curve = []
    if args.eps:
        eps = [float(e) for e in args.eps.split(",") if e.strip()]
        for a in attacks:
            curve += budget_curve(predictor, data, budget, a, eps, **ev)
        if args.plot:
            plot_budget_curve(curve, args.plot)
    if args.json:
        print(json.dumps({"split": args.split, "budget": budget.to_json(), "rows": rows, "budget_curve": curve}))
        return 0
    print(f"{args.defense} ({args.preset}, {args.split} split, {args.budget}: {budget.iterations} iterations x "
          f"{budget.restarts} restarts, bound {budget.eps_m} m)")
    print(format_table(rows))
    if curve:
        print("\nbudget curve (default optimiser and rule)")
        print(format_table(curve))
        if args.plot:
            print(f"wrote {args.plot}")
    return 0
