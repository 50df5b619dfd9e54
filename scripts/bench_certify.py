"""Time per scenario of `bench certify` against the number of noisy samples N, and the smoothed
model's benign ADE against sigma (docs/CERTIFIED.md, "Cost").

    python scripts/bench_certify.py --preset quick --scenarios 24 --samples 128,256,512,1024
    python scripts/bench_certify.py --preset quick --scenarios 40 --sigmas 0.1,0.25,0.5,1 --samples 256

The model is trained or loaded through the Runner exactly as `bench run` does (same model key and
cache); ``--threads`` sets torch's threads for the certification only, after the model is loaded, so
the model key stays the preset's.
"""

from __future__ import annotations

import trajrobust  # noqa: F401  (first: pins the CPU kernels before numpy and torch load)

import argparse
import time
from pathlib import Path

import torch

from trajrobust.certify import DEFAULT_SIGMA_M, CertifySettings, certify_cell
from trajrobust.runner import RunConfig, Runner


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--preset", default="quick")
    p.add_argument("--dataset", default="synthetic")
    p.add_argument("--defense", default="original")
    p.add_argument("--train-attack", default="ade")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--cache-dir", type=Path, default=None)
    p.add_argument("--scenarios", type=int, default=24, help="scenarios timed per setting")
    p.add_argument("--samples", default="128,256,512,1024", help="comma list of N")
    p.add_argument("--sigmas", default=str(DEFAULT_SIGMA_M), help="comma list of sigma (m)")
    p.add_argument("--threads", type=int, default=None, help="torch threads while certifying (default the preset's)")
    p.add_argument("--target", type=int, default=400, help="scenarios the projected time is for")
    args = p.parse_args()
    cfg = RunConfig(dataset=args.dataset, preset=args.preset, seed=args.seed, progress=False,
                    **({"cache_dir": args.cache_dir} if args.cache_dir else {}))
    runner = Runner(cfg)
    t0 = time.time()
    runner.model(args.defense, args.train_attack)
    print(f"model loaded or trained in {time.time() - t0:.1f} s")
    if args.threads:
        torch.set_num_threads(args.threads)
    print(f"torch threads {torch.get_num_threads()}; {args.preset} {args.defense}; {args.scenarios} scenarios per row")
    radii = CertifySettings().radii_m
    print(f"| sigma (m) | N | s / scenario (wall) | s / scenario (CPU) | {args.target} scenarios (min, wall) | "
          f"smoothed ADE | base ADE | "
          + " | ".join(f"ADE bound r={r:g}" for r in radii) + " |")
    print("|---" * (7 + len(radii)) + "|")
    for sigma in [float(s) for s in args.sigmas.split(",")]:
        for n in [int(s) for s in args.samples.split(",")]:
            settings = CertifySettings(sigma_m=sigma, samples=n)
            cpu = time.process_time()  # CPU time: what the work costs on a core of its own
            res = certify_cell(runner, args.defense, args.train_attack, settings, scenarios=args.scenarios)
            per = res.seconds / max(res.counts["scenarios"], 1)
            per_cpu = (time.process_time() - cpu) / max(res.counts["scenarios"], 1)
            s = res.summary.set_index("radius_m")
            bounds = " | ".join(f"{s.loc[r, 'ade_upper']:.2f}" for r in radii)
            print(f"| {sigma:g} | {n} | {per:.3f} | {per_cpu:.3f} | {per * args.target / 60:.1f} | "
                  f"{s['benign_ade_smoothed'].iloc[0]:.3f} | {s['benign_ade_base'].iloc[0]:.3f} | {bounds} |", flush=True)


if __name__ == "__main__":
    main()
