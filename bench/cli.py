"""The ``bench`` command line.

    bench run --defense ssat --train-attack ade --test-attack all      # train (or load) and evaluate
    bench list [datasets|attacks|defenses|models]                      # what is registered, and from where
    bench data inspect|export ...                                      # real dataset adapters
    bench perf attack|strength|data ...                                # speed and strength benchmarks
    bench matrix / bench tables / bench leaderboard                    # the generalization matrix and tables
    bench audit --defense original                                     # attack ensemble, worst case, masking checks
    bench certify --defense original                                   # certified bounds by median smoothing

Options every command shares: ``--device``, ``--cache-dir`` (env ``TRAJROBUST_CACHE``),
``--tracking-uri`` (env ``MLFLOW_TRACKING_URI``).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path
from typing import Any

from tabulate import tabulate

from trajrobust.argtypes import fraction, positive_metres, seed_number, thread_count
from trajrobust.registry import DEFAULT_PREDICTOR
from trajrobust import cachepaths


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--device", default="cpu", help="cpu | cuda | cuda:N (default cpu)")
    p.add_argument("--cache-dir", type=Path, default=cachepaths.default_cache_dir(),
                   help="datasets and trained models (env TRAJROBUST_CACHE; default .trajrobust_cache)")
    p.add_argument("--tracking-uri", default=os.environ.get("MLFLOW_TRACKING_URI", "sqlite:///mlflow.db"),
                   help="MLflow store (env MLFLOW_TRACKING_URI; default sqlite:///mlflow.db)")


def _run_args(p: argparse.ArgumentParser, test_attack: bool = True) -> None:
    p.add_argument("--dataset", default="synthetic", help="a registered dataset (bench list datasets)")
    p.add_argument("--root", type=Path, default=None, help="the dataset's folder (real datasets)")
    p.add_argument("--model", default=DEFAULT_PREDICTOR, help="a registered predictor (bench list models; default %(default)s)")
    p.add_argument("--defense", default="original", help="a registered defense (bench list defenses)")
    p.add_argument("--train-attack", default="ade",
                   help="attack to train under (defenses that train under one); others are keyed 'none'")
    if test_attack:
        p.add_argument("--test-attack", default="all", help="NAME[,NAME...] | all (the paper's three) | none")
    p.add_argument("--preset", default="quick", choices=["smoke", "quick", "real", "paper"])
    p.add_argument("--seed", type=seed_number, default=0)
    p.add_argument("--label-fraction", type=fraction, default=None, help="share of semantic labels used in training")
    p.add_argument("--on-error", default="raise", choices=["raise", "skip"], help="malformed dataset files")
    p.add_argument("--splits", default=None, help="train,val,test folder names of a real dataset")
    p.add_argument("--option", action="append", default=[], metavar="KEY=VALUE",
                   help="a defense option (repeatable), e.g. --option mixup_mode=ratio")
    p.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE", dest="overrides",
                   help="override a preset field (repeatable), e.g. --set train.epochs=6 --set sizes.train=400")
    p.add_argument("--tau", type=positive_metres, default=0.5, help="attack success threshold in metres (default 0.5)")
    if test_attack:
        p.add_argument("--export", type=Path, default=None, help="write DIR/<attack>.npz arrays")
        p.add_argument("--replay", type=Path, default=None, metavar="DIR",
                       help="replay DIR/<attack>.npz perturbations (another model's --export) on this run's model")
    p.add_argument("--no-track", action="store_true", help="do not log this run to MLflow")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.add_argument("--threads", type=thread_count, default=None,
                   help="torch threads (default: the preset's fixed count; 1 = bit-identical across processes)")
    p.add_argument("--amp", action="store_true", help="bfloat16 mixed precision for training on CUDA (off by default)")


def parse_options(items: list[str]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for it in items:
        if "=" not in it:
            raise SystemExit(f"bench: --option needs KEY=VALUE, got {it!r}")
        k, v = it.split("=", 1)
        try:
            out[k] = json.loads(v)
        except json.JSONDecodeError:
            out[k] = v
    return out


def run_config_from_args(args: argparse.Namespace):
    from trajrobust.runner import RunConfig, parse_test_attacks

    return RunConfig(dataset=args.dataset, root=args.root, model=args.model, defense=args.defense, train_attack=args.train_attack,
                     test_attacks=parse_test_attacks(args.test_attack), preset=args.preset, seed=args.seed,
                     device=args.device, cache_dir=args.cache_dir, export_dir=getattr(args, "export", None),
                     label_fraction=args.label_fraction, on_error=args.on_error,
                     split_names=tuple(args.splits.split(",")) if args.splits else None,
                     defense_options=parse_options(args.option), success_tau_m=args.tau, progress=not args.quiet,
                     overrides=list(args.overrides), amp=args.amp, threads=args.threads)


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


def cmd_list(args: argparse.Namespace) -> int:
    from trajrobust.registry import REGISTRIES, printable

    kinds = [args.kind] if args.kind else list(REGISTRIES)
    for kind in kinds:
        reg = REGISTRIES[kind]
        rows = [[printable(e.name), printable(e.source),
                 printable((e.obj.__doc__ or "").strip().splitlines()[0]) if (e.obj.__doc__ or "").strip() else ""]
                for e in reg.entries()]
        print(f"{kind}:")
        print(tabulate(rows, headers=["name", "source", "description"]))
        for w in reg.plugin_warnings:
            print(f"warning: {printable(w)}")
        print()
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="bench", description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("run", help="train (or load) a defense's model and evaluate it under attacks")
    _run_args(p)
    _common(p)
    p.set_defaults(func=cmd_run)
    p = sub.add_parser("list", help="registered datasets, attacks, defenses and models with their source")
    p.add_argument("kind", nargs="?", choices=["datasets", "attacks", "defenses", "models"])
    p.set_defaults(func=cmd_list)
    perf = sub.add_parser("perf", help="speed benchmarks").add_subparsers(dest="perf_command", required=True)
    _add_optional(sub, perf)
    return parser


def _add_optional(sub, perf) -> None:
    """Commands whose modules register their own parsers."""
    from trajrobust import perfcli

    perfcli.add_perf_attack_parser(perf, _common)
    perfcli.add_perf_strength_parser(perf, _common)
    from trajrobust import auditcli

    auditcli.add_audit_parser(sub, _common, _run_args)
    from trajrobust import certifycli

    certifycli.add_certify_parser(sub, _common, _run_args)
    from trajrobust import transfercli

    transfercli.add_transfer_parser(sub, _common, _run_args)
    from trajrobust import verifycli

    verifycli.add_verify_parser(sub, _common)
    try:
        from trajrobust import datacli
    except ImportError:
        datacli = None
    if datacli is not None:
        datacli.add_data_parser(sub)
        datacli.add_perf_data_parser(perf)
    try:
        from trajrobust import resultscli as tracking_cli
    except ImportError:
        tracking_cli = None
    if tracking_cli is not None:
        tracking_cli.add_parsers(sub, _common)


def error_line(exc: BaseException) -> str:
    """One line for a user error. A bare ``KeyError('seed')`` from a lookup in a file's record would
    print as ``'seed'``: say it is a missing field, and where the code looked for it."""
    if isinstance(exc, KeyError) and len(exc.args) == 1 and not str(exc.args[0]).count(" "):
        import traceback

        frames = [f for f in traceback.extract_tb(exc.__traceback__) if "trajrobust" in f.filename
                  or "/bench/" in f.filename or "/attacks/" in f.filename or "/defenses/" in f.filename
                  or "/datasets/" in f.filename]
        where = f" (looked up in {Path(frames[-1].filename).name}:{frames[-1].lineno}, {frames[-1].name})" if frames else ""
        return f"a record has no field {exc.args[0]!r}{where}: the input this command read lacks it"
    if isinstance(exc, ValueError) and "could not be broadcast" in str(exc):
        return f"arrays of mismatched shapes: {exc} (an input file's arrays do not match its scenarios)"
    return str(exc)


def main(argv: list[str] | None = None) -> int:
    # MKL may use fewer threads when the machine is busy, which changes float reduction order and
    # so the numbers; a fixed thread count needs it off (set before torch is first imported)
    os.environ.setdefault("MKL_DYNAMIC", "FALSE")
    parser = build_parser()
    args = parser.parse_args(argv)
    quiet = getattr(args, "quiet", False) and "TQDM_DISABLE" not in os.environ
    if quiet:
        os.environ["TQDM_DISABLE"] = "1"  # every tqdm bar, dataset builders' included
    try:
        return int(args.func(args) or 0)
    except (KeyError, ValueError, OSError, RuntimeError) as exc:
        # user errors (unknown names list the valid ones; bad files name file, row and problem)
        if os.environ.get("TRAJROBUST_TRACEBACK"):
            raise
        print(f"bench: error: {error_line(exc)}", file=sys.stderr)
        print("(set TRAJROBUST_TRACEBACK=1 for the traceback)", file=sys.stderr)
        return 2
    finally:
        if quiet:
            os.environ.pop("TQDM_DISABLE", None)


if __name__ == "__main__":
    sys.exit(main())
