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
from typing import Any

from trajrobust.cli.args import add_common_options, add_run_options, non_negative_metres
from trajrobust.cli.cells import cell_params, cell_runners, default_out, model_cells


def cmd_audit(args: argparse.Namespace) -> int:
    from trajrobust.audit import AuditSettings

    settings = AuditSettings(members=tuple(args.members.split(",")), objectives=tuple(args.objectives.split(",")),
                             margin_m=args.margin)
    for runner, defense, train_attack in cell_runners(args, model_cells(args, "audit")):
        _audit_one(runner, args, settings, defense, train_attack)
    return 0


def _audit_one(runner: Any, args: argparse.Namespace, settings: Any, defense_name: str, train_attack: str) -> None:
    from trajrobust.audit import render_markdown, run_audit, write_audit
    from trajrobust.predictor import DefendedPredictor
    from trajrobust.runkey import run_key

    cfg, p = runner.cfg, runner.preset
    defense = runner.defense(defense_name)
    spec = runner.spec(defense_name, train_attack)
    label = f"{defense_name} ({train_attack}), {args.dataset}/{args.preset}, seed {cfg.seed}"
    out = args.out or default_out(args, defense_name, train_attack, "audit")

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


def add_parser(sub: argparse._SubParsersAction) -> None:
    from trajrobust.audit import OBJECTIVES, member_names

    p = sub.add_parser("audit", help="attack ensemble with worst-case scoring and gradient-masking checks",
                       description=__doc__.split("\n\n")[0])
    add_run_options(p, test_attack=False)
    p.set_defaults(defense="original", train_attack="ade")
    p.add_argument("--members", default=",".join(member_names()),
                   help=f"comma list of ensemble members (default all that apply: {', '.join(member_names())})")
    p.add_argument("--objectives", default=",".join(OBJECTIVES), help="the attacks' objectives (default the paper's three)")
    p.add_argument("--margin", type=non_negative_metres, default=0.1,
                   help="flag when the gradient-free member beats every gradient member by more (m; default 0.1)")
    p.add_argument("--out", type=Path, default=None, help="output folder (default audit/<dataset>/<preset>/<cell>)")
    add_common_options(p)
    p.set_defaults(func=cmd_audit)
