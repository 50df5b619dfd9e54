#!/usr/bin/env python3
"""Where one training step of the predictor goes: batch, forward, backward, gradient clipping and
Adam, in ms (medians over ``--steps`` steps after ``--warmup``; one torch thread, a fresh model).

    python scripts/bench_train_step.py --dataset apolloscape --root ../shared/data/apolloscape

Run it beside nothing else, or say what ran beside it: on two shared cores the figures scale with
the load (docs/REAL_DATA.md, "Cost").
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path

import trajrobust  # noqa: F401  (first: it holds the CPU kernels to AVX2 before numpy and torch load)
import torch

from trajrobust.model.factory import build_predictor
from trajrobust.model.loss import loss_options, trajectory_loss
from trajrobust.runner import RunConfig, Runner
from trajrobust.train import batches


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--dataset", default="apolloscape")
    ap.add_argument("--root", default=None)
    ap.add_argument("--preset", default="real")
    ap.add_argument("--steps", type=int, default=40)
    ap.add_argument("--warmup", type=int, default=5)
    ap.add_argument("--cache-dir", default=None)
    args = ap.parse_args()
    torch.set_num_threads(1)
    cfg = RunConfig(dataset=args.dataset, root=Path(args.root) if args.root else None, preset=args.preset, seed=0,
                    progress=False, **({"cache_dir": Path(args.cache_dir)} if args.cache_dir else {}))
    runner = Runner(cfg)
    train = runner.split("train")
    preset = runner.preset
    torch.manual_seed(0)
    model = build_predictor(preset.model, train.t_hist, train.t_fut).train()
    opt = torch.optim.Adam(model.parameters(), lr=preset.train.lr)
    it = batches(train, preset.train.batch_size, preset.model.num_scales, shuffle_seed=0)
    parts: dict[str, list[float]] = {k: [] for k in ("batch", "forward", "backward", "clip", "adam")}
    for step in range(args.warmup + args.steps):
        t = [time.perf_counter()]
        _, batch = next(it)
        t.append(time.perf_counter())
        loss = trajectory_loss(model(batch), batch.fut, **loss_options(preset.model))["total"]
        t.append(time.perf_counter())
        opt.zero_grad(set_to_none=True)
        loss.backward()
        t.append(time.perf_counter())
        torch.nn.utils.clip_grad_norm_(model.parameters(), preset.train.grad_clip_norm)
        t.append(time.perf_counter())
        opt.step()
        t.append(time.perf_counter())
        if step >= args.warmup:
            for k, a, b in zip(parts, t, t[1:]):
                parts[k].append((b - a) * 1000)
    med = {k: statistics.median(v) for k, v in parts.items()}
    total = sum(med.values())
    print(f"{args.dataset} / {args.preset}: one step of {preset.train.batch_size} scenarios, {total:.1f} ms (sum of medians)")
    for k, v in med.items():
        print(f"  {k:8s} {v:7.1f} ms  {v / total:5.1%}")


if __name__ == "__main__":
    main()
