"""How much the numbers depend on the threat model: a sweep of the limits' percentile and of the bound.

For the preset's trained ``original`` and ``ssat`` (trained under ``--train-attack``) models, the
default setting's attack runs on the test subset under limits computed with each percentile of
``--percentiles`` (``max`` = the maximum rule) at the 1 m bound, and at each bound of ``--eps`` under
the dataset's default limits. Per point: Original's and SSAT's robust error (mean attacked metric
over the ADE, lateral and longitudinal attacks, as the leaderboard's), SSAT's mitigation, and how
many scenarios each attack could use. The models are trained once (or loaded from the cache);
only the evaluation's limits change, so every point measures the same two models. Writes
``OUT/threat_sweep.md``, ``.csv`` and ``.png``. Each finished point is appended to
``OUT/threat_sweep.rows.jsonl`` as it ends, so an interrupted sweep run again with the same options
computes only the points it lacks (a file written under other options is refused, not mixed in).

    python scripts/threat_sweep.py --dataset synthetic --preset quick --out results/quick
"""

from __future__ import annotations

import argparse
import csv
import io
import json
from dataclasses import replace
from pathlib import Path

import trajrobust  # noqa: F401  (first: it holds the CPU kernels to AVX2 before numpy and torch load)
import numpy as np

from trajrobust.datasets.limits import DEFAULT_PERCENTILE, PhysicalLimits
from trajrobust.evaluate import evaluate_attack
from trajrobust.io import atomic_write_bytes, atomic_write_text
from trajrobust.predictor import DefendedPredictor
from trajrobust.runner import Runner, RunConfig
from trajrobust.store.schema import TABLE_METRIC

ATTACKS = ("ade", "lateral", "longitudinal")


def limits_at(runner: Runner, percentile: float | None) -> PhysicalLimits:
    """The dataset's limits computed with ``percentile`` (None = the maximum) over its training split."""
    from trajrobust.datasets.synthetic.dataset import SyntheticDataset, train_limits
    from trajrobust.registry import DATASETS

    ds = DATASETS.get(runner.cfg.dataset)()
    opts = replace(runner.opts, limits_percentile=percentile, reference_limits=False)
    if isinstance(ds, SyntheticDataset):
        return train_limits(int(opts.seed), ds.limits_scenes(opts), percentile)
    root = ds.root_of(opts)
    outcome = ds._parse(root, ds.train_split, opts, lanes=False, capped=False)
    return ds._limits_from(outcome, opts, ds.train_split)


def robust_error(runner: Runner, predictor, limits: PhysicalLimits, eps: float, seed: int) -> tuple[float, int]:
    test = replace(runner.split("test"), limits=limits)
    budget = replace(runner.preset.eval_attack, eps_m=float(eps))
    vals, n = [], []
    for a in ATTACKS:
        out = evaluate_attack(predictor, test, a, budget, seed=seed, batch_size=runner.preset.eval_batch_size,
                              num_scales=runner.preset.model.num_scales, device=runner.device, progress=False)
        rec = out.records
        n.append(len(rec))
        vals.append(float(rec["adv_" + TABLE_METRIC[a]].mean()) if len(rec) else float("nan"))
    return float(np.mean(vals)), min(n)


def add_run_args(ap: argparse.ArgumentParser) -> None:
    """The options that pick the trained models (shared with scripts/tune_attack.py)."""
    ap.add_argument("--dataset", default="synthetic")
    ap.add_argument("--root", default=None)
    ap.add_argument("--preset", default="quick")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--cache-dir", default=".trajrobust_cache")


def runner_of(args: argparse.Namespace) -> Runner:
    return Runner(RunConfig(dataset=args.dataset, root=args.root, preset=args.preset, seed=args.seed,
                            cache_dir=args.cache_dir, progress=False))


def sweep_options(args: argparse.Namespace) -> dict:
    """What makes two sweeps' points comparable: the checkpoint's first line."""
    return {"options": {"dataset": args.dataset, "root": str(args.root), "preset": args.preset,
                        "seed": args.seed, "train_attack": args.train_attack}}


def load_checkpoint(path: Path, options: dict) -> dict[tuple[str, str], dict]:
    """The points an earlier sweep under the same options finished, keyed by (sweep, point)."""
    if not path.exists():
        path.write_text(json.dumps(options) + "\n")
        return {}
    lines = [ln for ln in path.read_text().splitlines() if ln.strip()]
    parsed = []
    for i, ln in enumerate(lines, 1):
        try:
            parsed.append(json.loads(ln))
        except json.JSONDecodeError as exc:
            if i == len(lines) and i > 1:  # the point in flight when a sweep was killed: computed again
                print(f"{path}: line {i} was cut short; its point runs again", flush=True)
                break
            raise SystemExit(f"{path}: line {i}: not JSON ({exc.msg}); delete it to start the sweep again")
    head, rows = (parsed[0] if parsed else None), parsed[1:]
    if head != options:
        raise SystemExit(f"{path}: written by a sweep with options {head}, not {options}; "
                         "use another --out or delete the file")
    return {(r["sweep"], r["point"]): r for r in rows}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    add_run_args(ap)
    ap.add_argument("--train-attack", default="ade")
    ap.add_argument("--percentiles", default="90,95,98,98.7,99,99.9,max")
    ap.add_argument("--eps", default="0.25,0.5,1,2")
    ap.add_argument("--out", type=Path, required=True)
    args = ap.parse_args(argv)
    runner = runner_of(args)
    models = {d: DefendedPredictor(runner.model(d, args.train_attack), runner.defense(d)) for d in ("original", "ssat")}
    default = runner.split("test").limits
    points = []
    for p in args.percentiles.split(","):
        pct = None if p.strip() == "max" else float(p)
        lim = default if pct == DEFAULT_PERCENTILE and "p98.7" in default.source else limits_at(runner, pct)
        points.append(("percentile", p.strip(), 1.0, lim))
    for e in args.eps.split(","):
        points.append(("bound", f"{float(e):g} m", float(e), default))
    args.out.mkdir(parents=True, exist_ok=True)
    checkpoint = args.out / "threat_sweep.rows.jsonl"
    done = load_checkpoint(checkpoint, sweep_options(args))
    rows = []
    for kind, label, eps, lim in points:
        if (kind, label) in done:
            rows.append(done[(kind, label)])
            print(f"kept from {checkpoint}: {kind} {label}", flush=True)
            continue
        re_o, n_o = robust_error(runner, models["original"], lim, eps, args.seed)
        re_s, n_s = robust_error(runner, models["ssat"], lim, eps, args.seed)
        rows.append({"sweep": kind, "point": label, "eps_m": eps, "lat_jerk_limit": lim.lat_jerk,
                     "original_robust_error": re_o, "ssat_robust_error": re_s,
                     "ssat_mitigation_pct": 100.0 * (1.0 - re_s / re_o) if re_o else float("nan"),
                     "scenarios": min(n_o, n_s)})
        with checkpoint.open("a") as fh:  # one line per point: a kill loses at most the point in flight
            fh.write(json.dumps(rows[-1]) + "\n")
        print(rows[-1], flush=True)
    head = list(rows[0])
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=head, lineterminator="\n")
    w.writeheader()
    for r in rows:
        w.writerow({k: (f"{v:.6f}" if isinstance(v, float) else v) for k, v in r.items()})
    atomic_write_text(args.out / "threat_sweep.csv", buf.getvalue())
    md = [f"# Threat-model sensitivity ({args.dataset}, preset {args.preset}, seed {args.seed}, SSAT trained under "
          f"{args.train_attack})", "",
          "Robust error = mean attacked metric over the ADE, lateral and longitudinal attacks (default setting); "
          "mitigation = 1 - SSAT's / Original's. Percentile rows: the limits computed with that per-frame percentile "
          "over the training tracks (max = the old rule), bound 1 m; bound rows: the dataset's default limits. "
          f"Command: `python scripts/threat_sweep.py --dataset {args.dataset} --preset {args.preset} --out DIR`.", "",
          "| sweep | point | lat. jerk limit (m/s^3) | scenarios | Original | SSAT | SSAT mitigation (%) |",
          "|---|---|---|---|---|---|---|"]
    for r in rows:
        md.append(f"| {r['sweep']} | {r['point']} | {r['lat_jerk_limit']:.1f} | {r['scenarios']} | "
                  f"{r['original_robust_error']:.2f} | {r['ssat_robust_error']:.2f} | {r['ssat_mitigation_pct']:.1f} |")
    atomic_write_text(args.out / "threat_sweep.md", "\n".join(md) + "\n")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 3.8))
    for ax, kind, xlabel in ((axes[0], "percentile", "limits' percentile"), (axes[1], "bound", "bound (m)")):
        rs = [r for r in rows if r["sweep"] == kind]
        x = np.arange(len(rs))
        ax.plot(x, [r["original_robust_error"] for r in rs], "o-", label="Original")
        ax.plot(x, [r["ssat_robust_error"] for r in rs], "s-", label="SSAT")
        ax.set_xticks(x, [r["point"] for r in rs])
        ax.set_xlabel(xlabel)
        ax.set_ylabel("robust error (m)")
        ax2 = ax.twinx()
        ax2.plot(x, [r["ssat_mitigation_pct"] for r in rs], "k:", label="SSAT mitigation")
        ax2.set_ylabel("SSAT mitigation (%)")
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    fig.suptitle(f"Threat-model sensitivity, {args.dataset} {args.preset} (default setting)", fontsize=11)
    fig.tight_layout()
    buf2 = io.BytesIO()
    fig.savefig(buf2, format="png", dpi=110, metadata={"Software": None})
    plt.close(fig)
    atomic_write_bytes(args.out / "threat_sweep.png", buf2.getvalue())
    print(f"wrote {args.out / 'threat_sweep.md'}, .csv, .png")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
