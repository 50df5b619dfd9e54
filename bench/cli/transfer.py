"""``bench transfer``: the paper's attacks found on one predictor's original model, replayed on another's.

    bench transfer --preset quick --seed 0                       # LaneGCN <-> Trajectron++
    bench transfer --preset quick --seeds 0,1,2 --models lanegcn,trajectron

Trains (or loads from the cache) each predictor's original model as ``bench run`` does, runs
:func:`trajrobust.transfer.run_transfer`, prints the rows and logs one ``transfer`` run per seed to
MLflow; ``bench tables`` renders them as ``table_transfer.md`` and ``.csv``, and exports them
with the other runs (``runs/transfers.json``).
"""

from __future__ import annotations

import argparse
from typing import Any

from trajrobust.cli.args import add_common_options, add_run_options, run_config_from_args
from trajrobust.registry import DEFAULT_PREDICTOR


def cmd_transfer(args: argparse.Namespace) -> int:
    from trajrobust.matrix.grid import parse_list, parse_seeds
    from trajrobust.registry import DATASETS, MODELS
    from trajrobust.runner import Runner

    DATASETS.entry(args.dataset)
    if args.defense != "original":
        raise ValueError(f"--defense {args.defense}: a transfer attacks each predictor's original model only")
    models = parse_list(args.models, tuple(MODELS.names()), "model", MODELS.names())
    if len(models) < 2:
        raise ValueError(f"--models {args.models}: a transfer needs two predictors or more")
    seeds = parse_seeds(args.seeds) if args.seeds else [args.seed]
    args.defense, args.train_attack, args.test_attack = "original", "ade", "none"
    for seed in seeds:
        args.seed = seed
        runners: dict[str, Any] = {}
        for m in models:
            args.model = m
            runners[m] = Runner(run_config_from_args(args))
        _transfer_one(args, runners)
    return 0


def _transfer_one(args: argparse.Namespace, runners: dict[str, Any]) -> None:
    from tqdm import tqdm

    from trajrobust.transfer import run_transfer

    first = next(iter(runners.values()))

    def work() -> dict[str, Any]:
        say = None if args.quiet else (lambda msg: tqdm.write(f"seed {first.cfg.seed}: {msg}"))
        result = run_transfer(runners, progress=say)
        doc = {"rows": result.rows, "model_keys": result.model_keys, "seconds": round(result.seconds, 1),
               "attacks": list(result.attacks)}
        print(format_rows(result.rows, first.cfg.seed))
        return doc

    if args.no_track:
        work()
        return
    from trajrobust import store

    uri = store.resolve_uri(args.tracking_uri)
    params = {"dataset": args.dataset, "preset": store.preset_label(args.preset, list(args.overrides)),
              "seed": str(first.cfg.seed), "models": ",".join(runners), "device": str(first.cfg.device),
              "eval_budget": str(first.preset.eval_attack.to_json())}
    run_id = store.start_transfer_run(uri, params)  # before the work: the UI shows its real start and duration
    store.tracked(uri, run_id, work, lambda doc, _: store.finish_transfer_run(uri, run_id, params, doc))
    print(f"tracked in {args.tracking_uri} (run {run_id})")


def format_rows(rows: list[dict[str, Any]], seed: int) -> str:
    from tabulate import tabulate

    table = [[r["source"], r["target"], r["attack"], r["n"], f"{r['benign']:.2f} -> {r['replayed']:.2f}",
              f"{r['white_box_target']:.2f}", f"{r['white_box_source']:.2f}"] for r in rows]
    return (f"\nTransfer, seed {seed} (the attack's own metric in m, on the same scenarios)\n"
            + tabulate(table, headers=["found on", "replayed on", "attack", "n", "benign -> replayed",
                                       "target white-box", "source white-box"]))


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("transfer", help="attacks found on one predictor replayed on another (the transfer table)",
                       description=__doc__.split("\n\n")[0])
    add_run_options(p, test_attack=False)
    p.add_argument("--models", default=f"{DEFAULT_PREDICTOR},trajectron",
                   help="comma list of predictors, two or more (default %(default)s)")
    p.add_argument("--seeds", default=None, help="comma list of seeds, one transfer run each (default: --seed)")
    add_common_options(p)
    p.set_defaults(func=cmd_transfer)
