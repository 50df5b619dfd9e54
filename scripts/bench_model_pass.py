#!/usr/bin/env python3
"""Forward + backward time of the predictor on a dataset's test batches (the attack's inner loop).

Run it once per commit to compare, alternating, in the same conditions (each commit installed in
its own virtual environment, e.g. from ``git worktree add /tmp/old <commit>``), and quote medians:

    /tmp/oldvenv/bin/python scripts/bench_model_pass.py --dataset apolloscape --root ../shared/data/apolloscape
    python scripts/bench_model_pass.py --dataset apolloscape --root ../shared/data/apolloscape

It prints the model code version and the median over ``--reps`` of the seconds for one pass over
``--scenarios`` test scenarios in batches of ``--batch`` (one torch thread, a fixed random model).
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path

import trajrobust  # noqa: F401  (first: it holds the CPU kernels to AVX2 before numpy and torch load)
import torch


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--dataset", default="apolloscape")
    ap.add_argument("--root", default=None)
    ap.add_argument("--preset", default="real")
    ap.add_argument("--scenarios", type=int, default=300)
    ap.add_argument("--batch", type=int, default=100)
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--cache-dir", default=".trajrobust_cache")
    args = ap.parse_args()
    torch.set_num_threads(1)
    from trajrobust.model import lanegcn
    from trajrobust.model.factory import build_predictor
    from trajrobust.runner import RunConfig, Runner
    from trajrobust.train import batches

    runner = Runner(RunConfig(dataset=args.dataset, root=Path(args.root) if args.root else None, preset=args.preset,
                              progress=False, cache_dir=Path(args.cache_dir), overrides=[f"sizes.test={args.scenarios}"]))
    test = runner.split("test")
    torch.manual_seed(0)
    model = build_predictor(runner.preset.model, test.t_hist, test.t_fut)
    all_batches = [b for _, b in batches(test, args.batch, runner.preset.model.num_scales)]
    times = []
    for _ in range(args.reps):
        t0 = time.perf_counter()
        for b in all_batches:
            hist = b.hist.clone().requires_grad_(True)
            pred = model(b, hist)
            torch.autograd.grad(pred.traj.sum(), hist)
        times.append(time.perf_counter() - t0)
    print(f"{lanegcn.MODEL_CODE_VERSION}: {statistics.median(times):.3f} s per {len(test)} scenarios, forward + "
          f"backward (median of {args.reps}: {', '.join(f'{t:.3f}' for t in times)})")


if __name__ == "__main__":
    main()
