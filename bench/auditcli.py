"""``bench audit``: the attack ensemble with worst-case scoring on one trained defense.

    bench audit --preset quick --defense original
    bench audit --preset quick --defense standard-at --train-attack lateral --members pgd,spsa
    bench audit --preset quick --defense all --train-attack all     # every model of the quick matrix

``--defense`` and ``--train-attack`` take comma lists or ``all`` (the paper's nine defenses; ade,
lateral, longitudinal). Trains (or loads from the cache) each model as ``bench run`` does, audits it on the test
split's evaluation subset (``trajrobust.audit``), prints the per-member table, writes
``audit.json``, ``audit.md``, ``records.parquet`` and ``budget.png`` under ``--out`` and logs an
``audit`` run to MLflow (``bench tables`` ranks the leaderboard by it).
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any, Callable, Iterator

from trajrobust.argtypes import non_negative_metres


def model_cells(args: argparse.Namespace, folder: str) -> list[tuple[str, str]]:
    """The (defense, train attack) models ``--defense`` / ``--train-attack`` name, each once, in order;
    an ``--out`` that cannot hold them (or cannot be written) fails here, before any training."""
    from trajrobust import matrix as M
    from trajrobust.registry import ATTACKS, DATASETS, DEFENSES

    DATASETS.entry(args.dataset)
    defenses = M.parse_list(args.defense, M.PAPER_DEFENSES, "defense", DEFENSES.names())
    train_attacks = M.parse_list(args.train_attack, M.PAPER_TRAIN_ATTACKS, "attack", ATTACKS.names())
    cells: list[tuple[str, str]] = []
    for d in defenses:
        for ta in (train_attacks if DEFENSES.get(d).uses_train_attack else ["none"]):
            if (d, ta) not in cells:
                cells.append((d, ta))
    if args.out is not None and len(cells) > 1:
        raise ValueError(f"--out names one folder, but {len(cells)} models are given; leave it out "
                         f"(each goes to {folder}/<dataset>/<preset>/<defense>-<train attack>-s<seed>)")
    for defense, train_attack in cells:
        check_out_folder(args.out or default_out(args, defense, train_attack, folder))
    return cells


def cell_runners(args: argparse.Namespace, cells: list[tuple[str, str]]) -> Iterator[tuple[Any, str, str]]:
    """A Runner per model (as ``bench run`` would make it), the dataset loaded once."""
    from trajrobust.cli import run_config_from_args
    from trajrobust.runner import Runner

    args.test_attack = "none"
    runner = None
    for defense, train_attack in cells:
        args.defense, args.train_attack = defense, train_attack if train_attack != "none" else "ade"
        fresh = Runner(run_config_from_args(args))
        if runner is not None:
            fresh._sets = runner._sets  # same dataset: built once
        runner = fresh
        yield runner, defense, train_attack


def cell_params(args: argparse.Namespace, cfg: Any, defense: str, train_attack: str, model_key: str) -> dict[str, str]:
    """The MLflow params every per-model run (audit, certify) logs: which model, where."""
    from trajrobust import store

    return {"dataset": args.dataset, "preset": store.preset_label(args.preset, list(args.overrides)),
            "seed": str(cfg.seed), "defense": defense, "train_attack": train_attack, "model": cfg.model,
            "model_key": model_key, "device": str(cfg.device)}


def cmd_audit(args: argparse.Namespace) -> int:
    from trajrobust.audit import AuditSettings

    settings = AuditSettings(members=tuple(args.members.split(",")), objectives=tuple(args.objectives.split(",")),
                             margin_m=args.margin)
    for runner, defense, train_attack in cell_runners(args, model_cells(args, "audit")):
        _audit_one(runner, args, settings, defense, train_attack)
    return 0


def default_out(args: argparse.Namespace, defense: str, train_attack: str, folder: str = "audit") -> Path:
    return Path(folder) / args.dataset / args.preset / f"{defense}-{train_attack}-s{args.seed}"


def check_out_folder(out: Path) -> None:
    """An output folder the audit can write: absent, or a real folder (not a file, not a symlink)."""
    if out.is_symlink():
        raise ValueError(f"--out {out}: is a symlink; the audit writes only into a real folder")
    if out.exists() and not out.is_dir():
        raise ValueError(f"--out {out}: is a file, not a folder")
    for parent in out.parents:
        if parent.exists() and not parent.is_dir():
            raise ValueError(f"--out {out}: {parent} is a file, not a folder")


def _audit_one(runner: Any, args: argparse.Namespace, settings: Any, defense_name: str, train_attack: str) -> None:
    from trajrobust.audit import render_markdown, run_audit, write_audit
    from trajrobust.predictor import DefendedPredictor
    from trajrobust.runkey import run_key

    cfg, p = runner.cfg, runner.preset
    defense = runner.defense(defense_name)
    spec = runner.spec(defense_name, train_attack)
    label = f"{defense_name} ({train_attack}), {args.dataset}/{args.preset}, seed {cfg.seed}"
    out = args.out or default_out(args, defense_name, train_attack)

    def work() -> Any:
        predictor = DefendedPredictor(runner.model(defense_name, train_attack), defense)
        result = run_audit(predictor, defense, runner.split("test"), p.eval_attack, seed=cfg.seed,
                           batch_size=p.eval_batch_size, num_scales=p.model.num_scales, device=runner.device,
                           tau_m=cfg.success_tau_m, settings=settings, progress=cfg.progress)
        for path in write_audit(result, out, label):
            print(f"wrote {path}")
        print(render_markdown(result, label))
        return result

    if args.no_track:
        work()
        return
    from trajrobust import store

    uri = store.resolve_uri(args.tracking_uri)
    params = {**cell_params(args, cfg, defense_name, train_attack, run_key(spec, "model")),
              "objectives": ",".join(settings.objectives), "eval_budget": str(p.eval_attack.to_json())}
    run_id = store.start_audit_run(uri, params)  # before the work: the UI shows its real start and duration
    store.tracked(uri, run_id, work, lambda result, _: store.finish_audit_run(
        uri, run_id, {**params, "members": ",".join(result.settings["members"])}, result, Path(out)))
    print(f"tracked in {args.tracking_uri} (run {run_id})")


def add_audit_parser(sub: Any, common: Callable[[argparse.ArgumentParser], None],
                     run_args: Callable[..., None]) -> None:
    from trajrobust.audit import OBJECTIVES, member_names

    p = sub.add_parser("audit", help="attack ensemble with worst-case scoring and gradient-masking checks",
                       description=__doc__.split("\n\n")[0])
    run_args(p, test_attack=False)
    p.set_defaults(defense="original", train_attack="ade")
    p.add_argument("--members", default=",".join(member_names()),
                   help=f"comma list of ensemble members (default all that apply: {', '.join(member_names())})")
    p.add_argument("--objectives", default=",".join(OBJECTIVES), help="the attacks' objectives (default the paper's three)")
    p.add_argument("--margin", type=non_negative_metres, default=0.1,
                   help="flag when the gradient-free member beats every gradient member by more (m; default 0.1)")
    p.add_argument("--out", type=Path, default=None, help="output folder (default audit/<dataset>/<preset>/<cell>)")
    common(p)
    p.set_defaults(func=cmd_audit)
