"""The ``bench matrix``, ``bench tables`` and ``bench leaderboard`` commands (docs/TRACKING.md).

    bench matrix --dataset synthetic --preset smoke [--seeds 0,1] [--executor process --jobs 2]
    bench tables --out results/smoke [--dataset synthetic] [--preset smoke] [--export-runs]
    bench tables --from results/smoke/runs --out /tmp/smoke
    bench leaderboard [--dataset synthetic] [--preset smoke]
    bench leaderboard --site /tmp/site [--cards results] [--mlflow-url http://127.0.0.1:5000]
    bench leaderboard --add my-defense --cards results/quick   (a plugin's entry beside the committed ones)
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from trajrobust.cli.args import add_common_options, fraction, positive_metres, resample_count, thread_count
from trajrobust.registry import DEFAULT_PREDICTOR


def add_parsers(sub: argparse._SubParsersAction) -> None:
    """Register the three commands on ``bench``'s subparsers."""
    p = sub.add_parser("matrix", help="run (or resume) the grid of defenses x train attacks x seeds",
                       description="Run every cell of the grid that the store does not hold yet (docs/TRACKING.md).")
    p.add_argument("--dataset", default="synthetic", help="a registered dataset (bench list datasets)")
    p.add_argument("--root", type=Path, default=None, help="the dataset's folder (real datasets)")
    p.add_argument("--models", default=DEFAULT_PREDICTOR,
                   help="predictor(s), NAME[,NAME...] (bench list models): one grid each, in order; default lanegcn")
    p.add_argument("--defenses", default="all",
                   help="NAME[,NAME...] | all (the paper's nine and ssat-benign, the SSAT family's 'without AT')")
    p.add_argument("--train-attacks", default="all", help="NAME[,NAME...] | all (ade, lateral, longitudinal)")
    p.add_argument("--test-attacks", default="all", help="NAME[,NAME...] | all (ade, lateral, longitudinal)")
    p.add_argument("--preset", default="quick", help="smoke | quick | real | paper (or a preset a plugin registered)")
    p.add_argument("--seeds", default="0", help="0 | 0,1,2 | 0-4")
    p.add_argument("--executor", default="auto", choices=["auto", "sequential", "process", "submitit"],
                   help="auto (default): process workers on a CPU, one per --threads cores; sequential on a GPU")
    p.add_argument("--jobs", type=int, default=0,
                   help="parallel workers (process, submitit; default 0 = cores // threads)")
    p.add_argument("--threads", type=thread_count, default=None,
                   help="torch threads per cell (default: the preset's torch_threads), the same for every executor")
    p.add_argument("--label-fraction", type=fraction, default=None, help="share of semantic labels used in training")
    p.add_argument("--on-error", default="raise", choices=["raise", "skip"], help="malformed dataset files")
    p.add_argument("--splits", default=None, help="train,val,test folder names of a real dataset")
    p.add_argument("--tau", type=positive_metres, default=0.5, help="attack success threshold in metres (default 0.5)")
    p.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE", dest="overrides",
                   help="override a preset field for every cell (repeatable), e.g. --set train.epochs=6; "
                        "tables name the result PRESET[FIELD=VALUE,...]")
    p.add_argument("--plan", action="store_true", help="only list the cells and their state in the store")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    g = p.add_argument_group("submitit (--executor submitit)")
    g.add_argument("--submitit-folder", type=Path, default=None, help="job logs (default <cache-dir>/submitit)")
    g.add_argument("--timeout-min", type=int, default=720, help="per-cell job time limit in minutes")
    g.add_argument("--slurm-partition", default=None)
    g.add_argument("--gpus-per-node", type=int, default=0, help="GPUs per cell job (use with --device cuda)")
    add_common_options(p)
    p.set_defaults(func=cmd_matrix)

    p = sub.add_parser("tables", help="the paper's tables, figures and the leaderboard, from the store only")
    p.add_argument("--out", type=Path, required=True, help="output folder")
    p.add_argument("--dataset", action="append", default=None,
                   help="dataset(s) to include (repeat or comma list; default every dataset in the store)")
    p.add_argument("--preset", default=None,
                   help="preset to report, e.g. smoke or smoke[train.epochs=6] (default: the only one in the store)")
    p.add_argument("--bootstrap", type=resample_count, default=1000, help="bootstrap resamples for the leaderboard's CIs")
    p.add_argument("--from", dest="from_dir", type=Path, action="append", default=None, metavar="DIR",
                   help="read a committed run export (e.g. results/quick/runs) instead of the store; repeat it "
                        "to merge a submission's export into a folder's (the first wins for a cell in both)")
    p.add_argument("--export-runs", action="store_true",
                   help="also write OUT/runs/: the runs behind the tables, for bench tables --from")
    p.add_argument("--ship-weights", default=None, metavar="SEEDS|all|none",
                   help="also write OUT/weights/<model key>.safetensors for the cells of these seeds (comma "
                        "list), from the store: the weights the cards reference and bench verify re-evaluates "
                        "(default with --export-runs from a store: all, since every seed's numbers are verified)")
    p.add_argument("--where", action="append", default=[], metavar="PARAM=VALUE",
                   help="keep only runs with this logged parameter (repeatable), e.g. --where result_key=KEY")
    p.add_argument("--exclude-run", action="append", default=[], metavar="RUN_ID",
                   help="leave this run out (repeatable): a cell with two runs is an error until one is left out")
    p.add_argument("--allow-dirty", action="store_true",
                   help="accept cells or tables code with uncommitted changes (the tables say so)")
    p.add_argument("--allow-mixed", action="store_true",
                   help="accept cells from several commits (the tables list every commit)")
    p.add_argument("--no-track", action="store_true",
                   help="do not log the written files to the store as a 'tables' run (never done with --from)")
    p.add_argument("--force", action="store_true",
                   help="write into a non-empty --out that is not an earlier bench tables output")
    p.add_argument("--model", default=DEFAULT_PREDICTOR,
                   help="the predictor whose tables, claims and leaderboard to write (Table 1 shows every predictor "
                        "in the store; default lanegcn)")
    add_common_options(p)
    p.set_defaults(func=cmd_tables)

    p = sub.add_parser("leaderboard", help="print the leaderboard (robust error, mitigation, CIs) from the store")
    p.add_argument("--dataset", action="append", default=None, help="dataset(s) (default every one in the store)")
    p.add_argument("--preset", default=None, help="preset (default: the only one in the store)")
    p.add_argument("--bootstrap", type=resample_count, default=1000)
    p.add_argument("--json", action="store_true", help="print the JSON entries instead of the table")
    p.add_argument("--from", dest="from_dir", type=Path, default=None, metavar="DIR",
                   help="read a committed run export (e.g. results/quick/runs) instead of the store")
    p.add_argument("--site", type=Path, default=None, metavar="DIR",
                   help="write DIR/index.html, a sortable, filterable, self-contained page built from the cards only")
    p.add_argument("--cards", type=Path, default=None, metavar="DIR",
                   help="with --site: where the cards are (every leaderboard/<dataset>/<preset>/*.json under DIR; "
                        "default results); with --add: the tables folder whose leaderboard/ gets the entries "
                        "(e.g. results/quick)")
    p.add_argument("--replace", action="store_true",
                   help="with --add: replace a card of the same defense that is already there (refused otherwise: "
                        "adding 'original' would silently overwrite the reference every mitigation is measured from)")
    p.add_argument("--rebuilt", type=Path, default=None, metavar="FILE",
                   help="with --site (CI): publish only cards of the results folders listed in FILE (those "
                        "scripts/ci_results.sh rebuilt), each with a verification record that still holds")
    p.add_argument("--include-fixtures", action="store_true",
                   help="with --site: also show the smoke preset's cards (CI fixtures, labelled so)")
    p.add_argument("--mlflow-url", default=None, metavar="URL",
                   help="with --site: link each entry's runs to this MLflow server (default MLFLOW_TRACKING_URI "
                        "when it is an http(s) server; none for a sqlite store)")
    p.add_argument("--add", default=None, metavar="DEFENSE[,DEFENSE]",
                   help="put these defenses' entries (built from the store or --from) into --cards DIR's "
                        "leaderboard/<dataset>/<preset>/ beside the cards there and re-rank them all")
    add_common_options(p)
    p.set_defaults(func=cmd_leaderboard)


def _datasets(values: list[str] | None) -> list[str] | None:
    if not values:
        return None
    return [d.strip() for v in values for d in v.split(",") if d.strip()]


def _where(pairs: list[str]) -> dict[str, str]:
    out = {}
    for pair in pairs:
        if "=" not in pair:
            raise ValueError(f"--where {pair!r}: expected PARAM=VALUE")
        k, v = pair.split("=", 1)
        out[k.strip()] = v.strip()
    return out


def cmd_matrix(args: argparse.Namespace) -> int:
    from dataclasses import replace

    from trajrobust import matrix as M
    from trajrobust.registry import ATTACKS, DEFENSES, MODELS
    from trajrobust.runner import parse_test_attacks

    mc = M.MatrixConfig(
        dataset=args.dataset, root=args.root,
        defenses=M.parse_list(args.defenses, M.ALL_DEFENSES, "defense", DEFENSES.names()),
        train_attacks=M.parse_list(args.train_attacks, M.PAPER_TRAIN_ATTACKS, "attack", ATTACKS.names()),
        test_attacks=parse_test_attacks(args.test_attacks, "--test-attacks"), preset=args.preset,
        seeds=M.parse_seeds(args.seeds),
        device=args.device, cache_dir=args.cache_dir, tracking_uri=args.tracking_uri, executor=args.executor,
        jobs=args.jobs, threads=args.threads, label_fraction=args.label_fraction, on_error=args.on_error,
        split_names=tuple(args.splits.split(",")) if args.splits else None, success_tau_m=args.tau,
        overrides=list(args.overrides), progress=not args.quiet, submitit_folder=args.submitit_folder,
        timeout_min=args.timeout_min,
        slurm_partition=args.slurm_partition, gpus_per_node=args.gpus_per_node)
    from trajrobust.overrides import apply_overrides
    from trajrobust.presets import get_preset

    preset = apply_overrides(get_preset(mc.preset), mc.overrides)  # unknown names and fields fail here, before any work
    models = M.parse_list(args.models, (DEFAULT_PREDICTOR,), "model", MODELS.names())
    _check_models_fit(models, mc.defenses, preset)
    if len(models) > 1:
        failed = 0
        for model in models:
            print(f"predictor {model}:")
            report = M.run_matrix(replace(mc, model=model)) if not args.plan else None
            if report is None:
                _print_plan(replace(mc, model=model))
                continue
            print(report.summary())
            failed += len(report.failed)
        return 1 if failed else 0
    mc = replace(mc, model=models[0])
    if args.plan:
        _print_plan(mc)
        return 0
    report = M.run_matrix(mc)
    print(report.summary())
    return 1 if report.failed else 0


def _add(args: argparse.Namespace, data: Any, entries: list[dict[str, Any]]) -> int:
    """``bench leaderboard --add``: the named defenses' cards (and pictures) into ``--cards``."""
    import tempfile

    from trajrobust.report.admission import add_entries
    from trajrobust.report.worst_scenario import figure_path, write_worst_figures

    if args.cards is None:
        raise ValueError("--add needs --cards DIR: the tables folder whose leaderboard/ gets the entries "
                         "(e.g. results/quick)")
    names = [d.strip() for d in args.add.split(",") if d.strip()]
    have = sorted({e["defense"] for e in entries})
    missing = [d for d in names if d not in have]
    if missing:
        raise ValueError(f"--add {', '.join(missing)}: no finished cells of it in the store (it has: {', '.join(have)})")
    chosen = [e for e in entries if e["defense"] in names]
    with tempfile.TemporaryDirectory(prefix="trajrobust-add-") as tmp:
        write_worst_figures(data, chosen, tmp)
        figures = {e["defense"]: figure_path(Path(tmp), e).read_bytes() for e in chosen
                   if figure_path(Path(tmp), e).exists()}
        paths = add_entries(chosen, args.cards, figures, replace=args.replace)
    for p in paths:
        print(f"wrote {p}")
    return 0


def _print_plan(mc: Any) -> None:
    from tabulate import tabulate

    from trajrobust import matrix as M
    from trajrobust import store

    uri = store.resolve_uri(mc.tracking_uri)
    planned, _ = M.plan(mc, uri, store.ensure_experiment(uri, mc.dataset))
    print(tabulate([[p.cell.seed, p.cell.defense, p.cell.train_attack, p.status, p.result_key, p.run_id or ""]
                    for p in planned], headers=["seed", "defense", "train attack", "state", "result key", "run"]))


def _check_models_fit(models: list[str], defenses: list[str], preset: Any) -> None:
    """Before any work: a defense that needs the predictor's feature tensor (SSAT and its variants)
    on a model that declares none is an error naming both."""
    from trajrobust.model.factory import build_predictor
    from trajrobust.registry import DEFENSES

    for m in models:
        refused = {}
        for d in defenses:  # each defense makes its network around the predictor, or says why not
            try:
                DEFENSES.get(d)().build_network(build_predictor(preset.model, 20, 30, m), preset.model, 20, 30)
            except ValueError as exc:
                refused[d] = str(exc)
        if refused:
            first = next(iter(refused.values()))
            raise ValueError(f"{first} (asked for: {', '.join(refused)}; pass --defenses without them)")


def _seeds(value: str) -> list[int]:
    from trajrobust.matrix.grid import parse_seeds

    return parse_seeds(value)


def _ship_seeds(args: argparse.Namespace, source: Any) -> list[int] | str | None:
    """The seeds whose weights ``bench tables`` ships: ``all`` (every seed of the report; the default
    when a store's runs are exported), a list, or none."""
    value = args.ship_weights or ("all" if args.export_runs and source is None else "none")
    if value == "none":
        return None
    return "all" if value == "all" else _seeds(value)


def _export_source(folders: list[Path] | None) -> Any:
    """None (the store), one export, or several merged (trajrobust.store.merged)."""
    from trajrobust.store.merged import MergedSource
    from trajrobust.store.source import ExportSource

    if not folders:
        return None
    return ExportSource(folders[0]) if len(folders) == 1 else MergedSource(folders)


def cmd_tables(args: argparse.Namespace) -> int:
    from trajrobust.report.writers import write_all

    source = _export_source(args.from_dir)
    paths = write_all(args.out, tracking_uri=args.tracking_uri, datasets=_datasets(args.dataset), preset=args.preset,
                      bootstrap=args.bootstrap, source=source, where=_where(args.where),
                      allow_dirty=args.allow_dirty, allow_mixed=args.allow_mixed, export_runs=args.export_runs,
                      force=args.force, model=args.model,
                      ship_weights=_ship_seeds(args, source), exclude_runs=args.exclude_run)
    for p in paths:
        print(f"wrote {p}")
    if source is None and not args.no_track:
        import json

        from trajrobust import store

        meta = json.loads((args.out / "meta.json").read_text())
        run_id = store.log_tables_run(store.resolve_uri(args.tracking_uri), meta["datasets"], args.out, meta)
        print(f"logged the files as tables run {run_id} in {args.tracking_uri}")
    return 0


def cmd_leaderboard(args: argparse.Namespace) -> int:
    import json

    from trajrobust.report.leaderboard import build_entries
    from trajrobust.report.leaderboard_render import render_markdown
    from trajrobust.report.load import load_report_data
    from trajrobust.store.source import ExportSource

    if args.site is not None:
        from trajrobust.report.site import ci_publishable, load_cards, publishable, write_site

        folder = args.cards or Path("results")
        every = load_cards(folder, keep_paths=True)
        cards = publishable(every, args.include_fixtures)
        left = [f"{len(every) - len(cards)} CI-fixture entries (--include-fixtures shows them)"] \
            if len(every) > len(cards) else []
        if args.rebuilt is not None:  # CI: only what it rebuilt and what is verified
            listed = [Path(x) for x in args.rebuilt.read_text().split("\n") if x.strip()]
            cards, why = ci_publishable(cards, listed)
            left += why
        elif not cards:
            raise ValueError(f"{folder}: only CI-fixture cards (preset smoke); pass --include-fixtures to show them")
        for c in every:
            c.pop("_path", None)
        page = write_site(cards, args.site, args.mlflow_url,
                          note="; ".join(f"left out: {x}" for x in left) if args.rebuilt is not None else "")
        print(f"wrote {page} ({len(cards)} entries from {folder})" + "".join(f"\n  left out: {x}" for x in left))
        return 0
    source = ExportSource(args.from_dir) if args.from_dir is not None else None
    data = load_report_data(args.tracking_uri, _datasets(args.dataset), args.preset, source=source)
    entries = build_entries(data, bootstrap=args.bootstrap)
    if args.add is not None:
        return _add(args, data, entries)
    if args.json:
        json.dump(entries, sys.stdout, indent=1, sort_keys=True)
        print()
    else:
        print(render_markdown(entries, data.provenance_line()))
    return 0
