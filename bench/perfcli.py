"""``bench perf attack``: the batched attack against the one-scenario-at-a-time reference.

Same trained model (the preset's ``original`` model, trained or loaded from the cache), same
scenarios, same settings; the figures come from ``trajrobust.attacks.perf.benchmark_attack``.
"""

from __future__ import annotations

import argparse
import json


def add_perf_attack_parser(perf_sub, common) -> None:
    p = perf_sub.add_parser("attack", help="batched vs reference (one scenario at a time) attack speed")
    p.add_argument("--preset", default="quick", choices=["smoke", "quick", "paper"])
    p.add_argument("--dataset", default="synthetic")
    p.add_argument("--root", default=None)
    p.add_argument("--attack", default="ade")
    p.add_argument("--scenarios", type=int, default=None, help="how many test scenarios (default: the eval batch)")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", action="store_true", help="print one JSON object")
    common(p)
    p.set_defaults(func=cmd_perf_attack)


def cmd_perf_attack(args: argparse.Namespace) -> int:
    from trajrobust.attacks.perf import benchmark_attack
    from trajrobust.batch import collate
    from trajrobust.predictor import DefendedPredictor
    from trajrobust.registry import ATTACKS, DEFENSES
    from trajrobust.runner import RunConfig, Runner

    runner = Runner(RunConfig(dataset=args.dataset, root=args.root, preset=args.preset, seed=args.seed,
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
