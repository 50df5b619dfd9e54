"""Estimate the cost of the paper preset's full matrix from a measurement on this machine.

    python scripts/estimate_paper_cost.py [--device cpu|cuda] [--gpu-speedup 40]

Method: time one forward+backward of the paper-width model (3.7 M parameters) on a batch of 32
paper-preset synthetic scenarios (70 m lane crop, 2.5 m segments), median of a few repeats; count
how many such batch-steps the whole matrix needs (benign training, adversarial training with its
train-time attack, Zhang's evaluation attack without early stopping as an upper bound, benign
evaluation); multiply. On a CPU the GPU figure is the CPU figure divided by ``--gpu-speedup`` (an
assumption, printed as such); run it with ``--device cuda`` on the GPU itself for a measured one.
"""

from __future__ import annotations

import argparse
import math
import statistics
import time

import trajrobust  # noqa: F401  (first: it holds the CPU kernels to AVX2 before numpy and torch load)
import torch

from trajrobust.api import DatasetOptions
from trajrobust.batch import collate
from trajrobust.model.lanegcn import LaneGCN, num_parameters
from trajrobust.model.loss import trajectory_loss
from trajrobust.presets import PAPER
from trajrobust.registry import DATASETS


def step_seconds(device: torch.device, repeats: int = 3) -> float:
    opts = DatasetOptions(seed=0, sizes={"train": 64, "val": 32, "test": 32}, extra={"num_scales": 6},
                          cache_dir=__import__("pathlib").Path("/tmp/trajrobust-estimate"))
    scen = DATASETS.get("synthetic")().build("val", opts).scenarios[:32]
    batch = collate(scen, num_scales=PAPER.model.num_scales).to(device)
    model = LaneGCN(PAPER.model, 20, 30).to(device)
    print(f"paper model: {num_parameters(model):,} parameters; lane nodes per scenario "
          f"{statistics.mean(s.lanes.num_nodes for s in scen):.0f}")
    times = []
    for _ in range(repeats + 1):
        t0 = time.perf_counter()
        loss = trajectory_loss(model(batch), batch.fut)["total"]
        loss.backward()
        if device.type == "cuda":
            torch.cuda.synchronize()
        times.append(time.perf_counter() - t0)
    return statistics.median(times[1:])  # the first includes warm-up


def matrix_steps() -> dict[str, float]:
    p, tc = PAPER, PAPER.train
    n_train = p.extra["synthetic_sizes"]["train"]
    n_test = p.extra["synthetic_sizes"]["test"]
    batches = math.ceil(n_train / tc.batch_size)
    ta, ea = p.train_attack, p.eval_attack
    benign = 2 * tc.epochs * batches  # original and train-smoothing from scratch
    finetune = 2 * tc.adv_epochs * batches + tc.aae_benign_epochs * batches  # heuristic, data aug, AAE benign
    adversarial = 12 * tc.adv_epochs * batches * (ta.iterations * ta.restarts + 3)  # attack + 2 evals + step
    cells = 18
    attacked = min(ea.subset or n_test, n_test)
    evaluation = cells * 3 * attacked * ea.restarts * ea.iterations / tc.batch_size
    benign_eval = cells * n_test / tc.batch_size / 2  # forward only ~ half a step
    return {"benign training": benign, "fine-tuning": finetune, "adversarial training": adversarial,
            "evaluation attacks (no early stop)": evaluation, "benign evaluation": benign_eval}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--gpu-speedup", type=float, default=40.0,
                    help="assumed GPU/this-CPU speed ratio when measuring on a CPU")
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    s = step_seconds(device)
    steps = matrix_steps()
    total = sum(steps.values())
    print(f"measured: {s:.3f} s per forward+backward of a 32-scenario batch on {device} ({args.threads} threads)")
    for k, v in steps.items():
        print(f"  {k:>36}: {v:12,.0f} batch-steps = {v * s / 3600:8.1f} h here")
    hours = total * s / 3600
    print(f"whole paper matrix: {total:,.0f} batch-steps = {hours:.0f} h on {device}")
    if device.type == "cpu":
        print(f"on a GPU {args.gpu_speedup:g}x faster than this (an assumption, not a measurement): "
              f"{hours / args.gpu_speedup:.0f} h")


if __name__ == "__main__":
    main()
