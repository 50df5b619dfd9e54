#!/usr/bin/env python3
"""What holding the CPU kernels to AVX2 costs: one training step under the pinned set against each
library's own choice (``TRAJROBUST_KERNELS=native``), side by side, interleaved (ABAB...) so a
change in the machine's load falls on both.

    python scripts/bench_kernels.py --dataset synthetic --preset quick --repeats 3

Each measurement is ``scripts/bench_train_step.py`` in a fresh process (the kernels are chosen when
torch and numpy load); the figure is the median over repeats of its sum of per-part medians. On a
CPU without AVX-512 the two sets are the same kernels and the ratio is 1 within noise.
"""

from __future__ import annotations

import argparse
import os
import re
import statistics
import subprocess
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
SETS = {"pinned (avx2)": {"TRAJROBUST_KERNELS": "avx2"}, "native": {"TRAJROBUST_KERNELS": "native"}}


def _env(env: dict[str, str]) -> dict[str, str]:
    from trajrobust import kernels

    return {**{k: v for k, v in os.environ.items() if k not in kernels.PINNED}, **env}


def capability(env: dict[str, str]) -> str:
    code = "import trajrobust, torch; print(torch.backends.cpu.get_cpu_capability())"
    return subprocess.run([sys.executable, "-c", code], env=_env(env), capture_output=True, text=True,
                          check=True).stdout.strip()


def one_step_ms(env: dict[str, str], args: argparse.Namespace) -> float:
    cmd = [sys.executable, str(HERE / "bench_train_step.py"), "--dataset", args.dataset, "--preset", args.preset,
           "--steps", str(args.steps), "--warmup", str(args.warmup)]
    if args.cache_dir:
        cmd += ["--cache-dir", args.cache_dir]
    if args.root:
        cmd += ["--root", args.root]
    out = subprocess.run(cmd, env=_env(env), capture_output=True, text=True, check=True).stdout
    found = re.search(r"scenarios, ([0-9.]+) ms", out)
    if not found:
        raise RuntimeError(f"bench_train_step.py printed no step time:\n{out}")
    return float(found.group(1))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--dataset", default="synthetic")
    ap.add_argument("--root", default=None)
    ap.add_argument("--preset", default="quick")
    ap.add_argument("--steps", type=int, default=40)
    ap.add_argument("--warmup", type=int, default=5)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--cache-dir", default=None, help="the dataset cache (default: bench's)")
    args = ap.parse_args()
    for name, env in SETS.items():
        print(f"{name}: ATen kernels {capability(env)}")
    times: dict[str, list[float]] = {name: [] for name in SETS}
    for _ in range(args.repeats):
        for name, env in SETS.items():
            times[name].append(one_step_ms(env, args))
    base = statistics.median(times["pinned (avx2)"])
    print(f"{args.dataset} / {args.preset}: one training step, ms (median of {args.repeats} processes)")
    for name, vals in times.items():
        med = statistics.median(vals)
        print(f"  {name:14s} {med:8.1f} ms   x{med / base:.3f} of pinned   ({', '.join(f'{v:.1f}' for v in vals)})")


if __name__ == "__main__":
    main()
