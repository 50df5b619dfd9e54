"""The budget study: every fine-tuning defense's candidate budgets, measured on validation only.

    python scripts/budget_study.py --dataset apolloscape --root /path/to/apolloscape --preset real \\
        --out docs/budgets/apolloscape [--seeds 0,1,2] [--jobs 2] [--defenses ssat,...] [--quiet]
    python scripts/budget_study.py --preset quick --out docs/budgets/synthetic

For each defense of ``trajrobust.budgetstudy`` (adversarial training under the ADE attack, the
augmentations), each candidate of its grid and each seed, it fine-tunes the preset's trained
Original (SSAT's family: its AAE stage) at that budget and measures, on the **validation** split:
benign ADE over the whole split and ADE under the ADE attack (default setting) on ``--val-subset``
scenarios drawn by the seed. Then it applies the rule (docs/BUDGETS.md) and writes into OUT:

- ``rows/*.json``: one measurement each (resumable: a row already there is not measured again, and
  every trained model is cached under its own key, so an interrupted study loses at most the
  models in flight);
- ``guard/*.json``: the training guard, one per (chosen candidate, other train attack, seed): did
  the model the matrix will train beat constant velocity on validation (a failure makes the rule
  choose again);
- ``study.md``: the table, the rule and the chosen budgets; ``study.png``: each candidate's robust
  error against its benign cost, the chosen one marked; ``chosen.json``: the choice, in the form of
  ``Preset.defense_budgets``, for the preset to record (the study never edits code).
``--render`` only re-renders from the rows.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import replace
from multiprocessing import get_context
from pathlib import Path
from typing import Any

from tqdm.auto import tqdm

from trajrobust import budgetstudy as study
from trajrobust.runkey import run_key
from trajrobust.runner import RunConfig, Runner


def _row_path(out: Path, defense: str, candidate: str, seed: int) -> Path:
    return out / "rows" / study.row_name(defense, candidate, seed)


def _write_json(path: Path, data: Any) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(data, indent=1, sort_keys=True) + "\n")
    os.replace(tmp, path)  # a row is whole or absent: an interrupted study never leaves half of one


def _measure(runner: Runner, defense: str, train_attack: str, subset: int) -> dict[str, float]:
    from trajrobust.evaluate import evaluate_attack, evaluate_benign
    from trajrobust.predictor import DefendedPredictor

    pred = DefendedPredictor(runner.model(defense, train_attack), runner.defense(defense))
    val, p = runner.split("val"), runner.preset
    ev = dict(batch_size=p.eval_batch_size, num_scales=p.model.num_scales, device=runner.device, progress=False)
    rec = evaluate_attack(pred, val, "ade", replace(p.eval_attack, subset=subset), seed=runner.cfg.seed, **ev).records
    return {"val_ade": float(evaluate_benign(pred, val, **ev)["ade"].mean()),
            "val_robust": float(rec["attack_metric_adv"].mean()),
            "val_robust_benign": float(rec["attack_metric_benign"].mean()), "val_robust_n": int(len(rec))}


def _runner(args: dict[str, Any], seed: int) -> Runner:
    """The unit's Runner: the study's dataset and preset, one thread, no bars."""
    return Runner(RunConfig(dataset=args["dataset"], root=args["root"], preset=args["preset"], seed=seed,
                            progress=False, threads=1, **({"cache_dir": args["cache_dir"]} if args["cache_dir"] else {})))


def _at_budget(runner: Runner, base_preset: Any, dataset: str, defense: str, cand: study.Candidate) -> Any:
    """Set ``cand`` as ``defense``'s budget, as the preset would record it (the same model key)."""
    budget = cand.budget(base_preset.train.finetune_lr_scale)
    runner.preset = replace(base_preset, defense_budgets={dataset: {defense: budget.to_json()}})
    return budget


def _guard_failed(path: Path) -> bool:
    return path.exists() and not json.loads(path.read_text())["passed"]


def _unit(args: dict[str, Any]) -> list[str]:
    """One (defense, seed): every candidate not yet measured. Runs in a worker process."""
    out, defense, seed = Path(args["out"]), args["defense"], args["seed"]
    runner = _runner(args, seed)
    done = []
    if defense == "original":
        path = _row_path(out, "original", "-", seed)
        if not path.exists():
            t0 = time.time()
            row = _measure(runner, "original", "none", args["val_subset"])
            _write_json(path, {"defense": "original", "candidate": "-", "seed": seed, **row, **_stamp(args),
                               "model_key": run_key(runner.spec("original", "none"), "model"),
                               "seconds": time.time() - t0, "budget": {"set": [], "options": {}}})
            done.append(path.name)
        return done
    train_attack = study.STUDY_TRAIN_ATTACK if defense in study.ADVERSARIAL else "none"
    base_preset = runner.preset
    extra = tuple(c for c in study.ATTACK_BUDGET_GRID if c.name in args.get("extra", ()))
    for cand in study.grid(defense, extra):
        path = _row_path(out, defense, cand.name, seed)
        if path.exists():
            continue
        budget = _at_budget(runner, base_preset, args["dataset"], defense, cand)
        key = run_key(runner.spec(defense, train_attack), "model")
        t0 = time.time()
        runner.epoch_log = []
        model_seconds = time.time()
        runner.model(defense, train_attack)
        model_seconds = time.time() - model_seconds
        row = _measure(runner, defense, train_attack, args["val_subset"])
        success = [r["train_success_rate"] for r in runner.epoch_log if "train_success_rate" in r]
        _write_json(path, {"defense": defense, "candidate": cand.name, "seed": seed, "train_attack": train_attack,
                           "budget": budget.to_json(), "model_key": key, **row, **_stamp(args),
                           "train_success_rate": success[-1] if success else None,
                           "train_seconds": model_seconds, "seconds": time.time() - t0})
        done.append(path.name)
    return done


def _guard_path(out: Path, defense: str, candidate: str, attack: str, seed: int) -> Path:
    return out / "guard" / study.guard_name(defense, candidate, attack, seed)


def _stamp(args: dict[str, Any]) -> dict[str, Any]:
    """What makes a record this study's (checked when the folder is read: budgetstudy.check_record)."""
    return {"dataset": args["dataset"], "preset": args["preset"], "val_subset": args["val_subset"]}


def _load(args: argparse.Namespace, folder: str = "rows") -> list[dict[str, Any]]:
    from trajrobust.budgetrender import load_rows

    return load_rows(args.out, folder, args.scale, dataset=args.dataset, preset=args.preset,
                     **({"val_subset": args.val_subset} if folder == "rows" else {}))


def _guard_unit(args: dict[str, Any]) -> list[str]:
    """One (defense, candidate, seed) of the training guard: its model under each other train attack
    of the matrix, trained as the matrix would, must beat constant velocity on validation. Stops at
    the first that does not (the candidate is then out). Runs in a worker process."""
    from trajrobust.train import DivergedStageError

    out, defense, seed = Path(args["out"]), args["defense"], args["seed"]
    runner = _runner(args, seed)
    extra = tuple(c for c in study.ATTACK_BUDGET_GRID if c.name in args.get("extra", ()))
    cand = next(c for c in study.grid(defense, extra) if c.name == args["candidate"])
    budget = _at_budget(runner, runner.preset, args["dataset"], defense, cand)
    done = []
    for attack in study.GUARD_TRAIN_ATTACKS:
        path = _guard_path(out, defense, cand.name, attack, seed)
        if _guard_failed(path):
            break
        if path.exists():
            continue
        t0 = time.time()
        try:
            runner.model(defense, attack)
            passed, error = True, None
        except DivergedStageError as exc:  # the training guard: the model is never saved
            passed, error = False, str(exc)
        _write_json(path, {"defense": defense, "candidate": cand.name, "seed": seed, "train_attack": attack,
                           "budget": budget.to_json(), "model_key": run_key(runner.spec(defense, attack), "model"),
                           "passed": passed, "error": error, "train_seconds": time.time() - t0,
                           "dataset": args["dataset"], "preset": args["preset"],
                           # a preset without the check (smoke) trains anything: "passed" then checked nothing
                           "checked": bool(runner.preset.beat_constant_velocity)})
        done.append(path.name)
        if not passed:
            break
    return done


def _guard(args: argparse.Namespace, common: dict[str, Any], seeds: list[int], defenses: list[str]) -> None:
    """The training guard (trajrobust.budgetstudy): until every adversarial defense's choice has
    trained under every other train attack for every seed, train the ones missing; a failure
    makes the rule choose again, and that choice is guarded in turn."""
    while True:
        summary = study.summarise(_load(args), seeds)
        extra = study.attack_budgets_that_matter(summary)  # as render's: the rows', whatever --defenses
        guard = _load(args, "guard")
        units = []
        for d in (d for d in defenses if d in study.ADVERSARIAL):
            mine = extra if d != "standard-at" else ()
            pick = study.choose(summary, d, mine, study.guard_failures(guard, d))
            if pick is None:
                continue
            for s in seeds:
                paths = [_guard_path(args.out, d, pick["candidate"], a, s) for a in study.GUARD_TRAIN_ATTACKS]
                if not all(p.exists() for p in paths) and not any(_guard_failed(p) for p in paths):
                    units.append(dict(common, defense=d, seed=s, candidate=pick["candidate"],
                                      extra=[c.name for c in mine]))
        if not units:
            return
        _run_units(units, args.jobs, "training guard", args.quiet, work=_guard_unit)


def _run_units(units: list[dict[str, Any]], jobs: int, desc: str, quiet: bool, work: Any = None) -> None:
    """Each unit in a worker process; a failed unit is named and stops the study (rows kept)."""
    bar = tqdm(total=len(units), desc=desc, disable=quiet, unit="unit")
    with ProcessPoolExecutor(max_workers=jobs, mp_context=get_context("forkserver")) as pool:
        futures = {pool.submit(work or _unit, u): u for u in units}
        for fut in as_completed(futures):
            u = futures[fut]
            try:
                fut.result()
            except Exception as exc:
                print(f"{u['defense']} seed {u['seed']}: {type(exc).__name__}: {exc}", file=sys.stderr)
                raise
            bar.update(1)
    bar.close()


def _extra(args: argparse.Namespace, seeds: list[int], defenses: list[str]) -> tuple[study.Candidate, ...]:
    # Standard AT measured in this folder (now or before) decides the second phase, whatever --defenses
    return study.attack_budgets_that_matter(study.summarise(_load(args), seeds))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--dataset", default="synthetic")
    ap.add_argument("--root", default=None)
    ap.add_argument("--preset", default="quick")
    ap.add_argument("--seeds", default="0,1,2")
    ap.add_argument("--defenses", default=",".join(study.ADVERSARIAL + study.AUGMENTATION))
    ap.add_argument("--val-subset", type=int, default=200, help="attacked validation scenarios per seed")
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--cache-dir", default=None)
    ap.add_argument("--out", required=True, type=Path)
    ap.add_argument("--render", action="store_true", help="only re-render the table and picture from the rows")
    ap.add_argument("--quiet", action="store_true")
    args = ap.parse_args(argv)
    try:
        return _main(args, argv)
    except (ValueError, OSError) as exc:  # bad input or a bad record: one line naming it, no traceback
        print(f"budget_study: error: {exc}", file=sys.stderr)
        return 2


def _seeds(text: str) -> list[int]:
    items = [s.strip() for s in text.split(",")]
    if not all(s.isdigit() for s in items):
        raise ValueError(f"--seeds: a comma-separated list of non-negative integers, got {text!r}")
    seeds = [int(s) for s in items]
    if len(set(seeds)) != len(seeds):
        raise ValueError(f"--seeds: {text!r} names a seed twice")
    return seeds


def _main(args: argparse.Namespace, argv: list[str] | None) -> int:
    from trajrobust.presets import PRESETS
    from trajrobust.settings import for_dataset

    seeds = _seeds(args.seeds)
    defenses = [d.strip() for d in args.defenses.split(",") if d.strip()]
    if not defenses:
        raise ValueError(f"--defenses: no defense in {args.defenses!r}")
    for d in defenses:
        study.grid(d)  # an unknown defense fails before any work
    if args.preset not in PRESETS:
        raise ValueError(f"--preset: unknown preset {args.preset!r} (one of {', '.join(PRESETS)})")
    args.scale = for_dataset(PRESETS[args.preset], args.dataset).train.finetune_lr_scale
    if args.out.exists() and not args.out.is_dir():
        raise ValueError(f"--out {args.out}: exists and is not a folder")
    if args.render and not (args.out / "rows").is_dir():
        raise ValueError(f"--render: {args.out / 'rows'} does not exist (run the study first)")
    if not args.render:
        try:  # an unwritable --out fails here, before any work
            (args.out / "rows").mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise ValueError(f"--out {args.out}: cannot make its rows/ ({exc.strerror or exc})") from None
    _load(args), _load(args, "guard")  # every record already there is this study's, before any work
    common = dict(out=str(args.out), dataset=args.dataset, root=args.root, preset=args.preset,
                  cache_dir=args.cache_dir, val_subset=args.val_subset)
    if not args.render:
        # Original first (every candidate's benign cost is against it), then the longest units first
        units = [dict(common, defense="original", seed=s) for s in seeds]
        units += sorted((dict(common, defense=d, seed=s) for d in defenses for s in seeds),
                        key=lambda u: -len(study.grid(u["defense"])))
        _run_units(units, args.jobs, "budget study", args.quiet)
        # the rule's second phase: the train-attack budgets that mattered on Standard AT, on the SSAT family
        extra = _extra(args, seeds, defenses)
        if extra:
            units = [dict(common, defense=d, seed=s, extra=[c.name for c in extra])
                     for d in defenses if d in study.ADVERSARIAL and d != "standard-at" for s in seeds]
            _run_units(units, args.jobs, f"second phase ({', '.join(c.name for c in extra)})", args.quiet)
        _guard(args, common, seeds, defenses)
    from trajrobust.budgetrender import render
    paths = render(args.out, seeds, defenses, dataset=args.dataset, preset=args.preset, scale=args.scale,
                   val_subset=args.val_subset,
                   command=" ".join(["python scripts/budget_study.py", *(argv if argv is not None else sys.argv[1:])]))
    for p in paths:
        print(p)
    for d, why in json.loads(paths[-1].read_text()).get("flagged", {}).items():
        print(f"budget_study: flagged: {d}: {why}", file=sys.stderr)  # never a silent choice
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
