"""``bench run``: train (or load) one defense's model and evaluate it under the test attacks.

    bench run --defense ssat --train-attack ade --test-attack all
    bench run --model trajectron --replay out/arrays     # replay another model's --export perturbations
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from trajrobust.cli.args import add_common_options, add_run_options, run_config_from_args
from trajrobust.cli.run_plan import format_plan
from trajrobust.cli.run_result import format_replay, format_result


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
    if cfg.export_dir is not None:  # a folder that cannot be written fails now, not after the training
        from trajrobust.runner import check_writable_dir

        check_writable_dir(Path(cfg.export_dir), "--export")
    runner = Runner(cfg)
    replays = None
    if getattr(args, "replay", None) is not None:  # a bad replay folder fails now, not after the training
        from trajrobust.replay import check_replays, load_replay, replay_dir

        replays = {name: (path, load_replay(path)) for name, path in replay_dir(args.replay).items()}
        check_replays(replays, runner.split("test"), runner.preset.eval_attack, runner.preset.eval_batch_size,
                      runner.preset.model.num_scales)
    # what it will train or reuse and under which threat model, before any work (flushed: a log
    # redirected to a file shows it before the first training line)
    print(format_plan(runner), flush=True)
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
    print(format_result(result, sum(1 for s in runner.split("test").scenarios if s.has_future)))
    if getattr(args, "replay", None) is not None:
        print(format_replay(replay_all(runner, result, args.replay, replays), result))
    exported = []
    if cfg.export_dir is not None:
        from trajrobust.export import write_exports

        exported = write_exports(result, cfg.export_dir)
    print(where_written(runner, result, args, run_id, exported))
    return 0


def where_written(runner: Any, result: Any, args: argparse.Namespace, run_id: str | None,
                  exported: list[Path]) -> str:
    """The run's end: where its numbers, records and models are (the MLflow run, the cache, exports)."""
    from trajrobust import cachepaths

    lines = ["\nWhere the results and models are:"]  # a model loaded from the cache was not written now
    for key in dict.fromkeys([*result.trained_weights, result.model_key]):
        done = "trained now" if key in result.trained_weights else "loaded from the cache"
        lines.append(f"  model {key} ({done}): {cachepaths.model_weights(runner.cache_dir, key)}")
    lines += [f"  export: {path}" for path in exported]
    if run_id is None:
        lines.append("  not tracked (--no-track): the tables above are this run's only record")
    else:  # the last line names the run (scripts read the id after "(run ")
        from trajrobust import store

        weights = ", the weights trained now" if result.trained_weights else ""  # a cached model's are in the cache
        lines.append("  the MLflow run: parameters, metrics and artifacts (config.json, epoch_log.json, records.parquet "
                     f"with one row per scenario and attack{weights})")
        lines.append(f"tracked in {args.tracking_uri}, experiment {store.experiment_name(result.config.dataset)} "
                     f"(run {run_id})")
    return "\n".join(lines)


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
