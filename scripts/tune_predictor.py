#!/usr/bin/env python3
"""Choose a predictor's settings on the validation split (never on test): one row per configuration.

Each configuration is a set of preset overrides (``--config NAME:KEY=VALUE,KEY=VALUE``). For each,
the ``original`` model of ``--model`` is trained (or loaded from the cache: every model has its
own key) on the preset's training split and measured on the **whole validation split**: top-1
ADE and FDE, minADE6, the constant-velocity ADE and the ratio. Rows are appended to ``--json`` as
they finish, so an interrupted sweep resumes where it stopped; ``--md`` renders the table (one
row per configuration and seed, or, once the rows hold several seeds, one row per configuration
with each seed's ADE and the mean: run the sweep once per ``--seed`` into the same ``--json``).

    python scripts/tune_predictor.py --dataset apolloscape --root ../shared/data/apolloscape \\
        --preset real --json tune.json --md tune.md \\
        --config base: --config frame2:model.frame_frames=2 --config wide:model.width=64
"""

from __future__ import annotations

import argparse
import json
import re
import time
from pathlib import Path

from trajrobust.evaluate import evaluate_benign
from trajrobust.predictor import DefendedPredictor
from trajrobust.runner import RunConfig, Runner


def parse_config(text: str) -> tuple[str, list[str]]:
    name, _, sets = text.partition(":")
    if not name:
        raise SystemExit(f"--config {text!r}: give NAME:KEY=VALUE,KEY=VALUE (NAME: for none)")
    return name, [s for s in re.split(r",(?![^\[]*\])", sets) if s]  # commas inside [..] belong to a list


def measure(runner: Runner) -> dict[str, float]:
    t0 = time.time()
    model = runner.model("original", "none")
    trained_s = time.time() - t0
    pred = DefendedPredictor(model, runner.defense("original"))
    df = evaluate_benign(pred, runner.split("val"), batch_size=runner.preset.eval_batch_size,
                         num_scales=runner.preset.model.num_scales, device=runner.device, progress=False)
    cv = float(df["cv_ade"].mean())
    return {"val_ade": float(df["ade"].mean()), "val_fde": float(df["fde"].mean()),
            "val_min_ade": float(df["min_ade"].mean()), "val_cv_ade": cv, "ade_over_cv": float(df["ade"].mean()) / cv,
            "n_val": int(len(df)), "seconds": round(trained_s, 1)}


def render(rows: list[dict], title: str) -> str:
    lines = [f"# {title}", "", "| configuration | overrides | val ADE (m) | val FDE | val minADE6 | CV ADE | ADE / CV | "
             "train s |", "|---|---|---|---|---|---|---|---|"]
    best = min(rows, key=lambda r: r["val_ade"])["name"] if rows else None
    for r in rows:
        mark = " **(lowest)**" if r["name"] == best else ""
        lines.append(f"| {r['name']}{mark} | {' '.join(f'`{o}`' for o in r['overrides']) or '(preset)'} | "
                     f"{r['val_ade']:.3f} | {r['val_fde']:.3f} | {r['val_min_ade']:.3f} | {r['val_cv_ade']:.3f} | "
                     f"{r['ade_over_cv']:.3f} | {r['seconds']:.0f} |")
    return "\n".join(lines) + "\n"


def render_seeds(rows: list[dict], title: str) -> str:
    """One row per configuration over its seeds: each seed's validation ADE, their mean and sample
    standard deviation, the mean over constant velocity and the mean minADE6. The lowest mean among
    the configurations with the most seeds is marked (a one-seed row is not compared with a mean)."""
    import statistics

    by_name: dict[str, list[dict]] = {}
    for r in rows:
        by_name.setdefault(r["name"], []).append(r)
    most = max((len({r["seed"] for r in rs}) for rs in by_name.values()), default=0)

    def mean(rs: list[dict], key: str) -> float:
        return statistics.fmean(r[key] for r in rs)

    full = {n: rs for n, rs in by_name.items() if len({r["seed"] for r in rs}) == most}
    best = min(full, key=lambda n: mean(full[n], "val_ade")) if full else None
    lines = [f"# {title}", "", "| configuration | overrides | val ADE per seed (m) | mean ± sd | mean / CV ADE | "
             "mean minADE6 | seeds |", "|---|---|---|---|---|---|---|"]
    for name, rs in by_name.items():
        rs = sorted(rs, key=lambda r: r["seed"])
        ades = [r["val_ade"] for r in rs]
        sd = statistics.stdev(ades) if len(ades) > 1 else float("nan")
        mark = " **(lowest)**" if name == best else ""
        lines.append(f"| {name}{mark} | {' '.join(f'`{o}`' for o in rs[0]['overrides']) or '(preset)'} | "
                     f"{' / '.join(f'{a:.3f}' for a in ades)} | {statistics.fmean(ades):.3f} ± {sd:.3f} | "
                     f"{statistics.fmean(ades) / mean(rs, 'val_cv_ade'):.3f} | {mean(rs, 'val_min_ade'):.3f} | "
                     f"{', '.join(str(r['seed']) for r in rs)} |")
    return "\n".join(lines) + "\n"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--dataset", default="apolloscape")
    ap.add_argument("--root", default=None)
    ap.add_argument("--preset", default="real")
    ap.add_argument("--model", default="lanegcn")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="applied to every configuration")
    ap.add_argument("--config", action="append", required=True, metavar="NAME:KEY=VALUE,...")
    ap.add_argument("--cache-dir", default=None)
    ap.add_argument("--json", required=True, help="rows, appended as they finish (resumes)")
    ap.add_argument("--md", default=None)
    args = ap.parse_args()
    out = Path(args.json)
    rows = json.loads(out.read_text()) if out.exists() else []
    done = {(r["name"], r["seed"], r["model"]) for r in rows}
    for name, sets in map(parse_config, args.config):
        if (name, args.seed, args.model) in done:
            continue
        cfg = RunConfig(dataset=args.dataset, root=Path(args.root) if args.root else None, model=args.model,
                        preset=args.preset, seed=args.seed, progress=False, overrides=[*args.set, *sets],
                        **({"cache_dir": Path(args.cache_dir)} if args.cache_dir else {}))
        row = {"name": name, "model": args.model, "seed": args.seed, "overrides": [*args.set, *sets],
               **measure(Runner(cfg))}
        rows.append(row)
        out.write_text(json.dumps(rows, indent=1))
        print(json.dumps(row), flush=True)
    if args.md:
        mine = [r for r in rows if r["model"] == args.model]
        if len({r["seed"] for r in mine}) > 1:  # several seeds: one row per configuration, with its mean
            text = render_seeds(mine, f"{args.model} on {args.dataset} validation ({args.preset}, "
                                      f"seeds {', '.join(str(s) for s in sorted({r['seed'] for r in mine}))})")
        else:
            text = render(mine, f"{args.model} on {args.dataset} validation ({args.preset}, seed {args.seed})")
        Path(args.md).write_text(text)


if __name__ == "__main__":
    main()
