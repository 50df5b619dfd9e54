"""The options several ``bench`` commands share, and argparse types for numeric options.

A NaN or an out-of-range number is refused at the command line, naming the option, instead of
silently changing what a run measures (``--tau nan`` made every attack fail, ``--margin -1`` forced
the audit's flag).
"""

from __future__ import annotations

import argparse
import json
import math
import os
from pathlib import Path
from typing import Any, Callable

from trajrobust import cachepaths
from trajrobust.registry import DEFAULT_PREDICTOR


def finite_number(minimum: float, *, strict: bool, unit: str = "m") -> Callable[[str], float]:
    """A type that accepts finite numbers above ``minimum`` (``strict``) or at least ``minimum``."""
    bound = f"> {minimum:g}" if strict else f">= {minimum:g}"

    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
        if not math.isfinite(value) or (value <= minimum if strict else value < minimum):
            raise argparse.ArgumentTypeError(f"{text!r}: needs a finite number {bound} {unit}".rstrip())
        return value

    parse.__name__ = "number"  # argparse names the type in its message
    return parse


positive_metres = finite_number(0.0, strict=True)
non_negative_metres = finite_number(0.0, strict=False)


def fraction(text: str) -> float:
    """A share in [0, 1] (``--label-fraction``)."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not (0.0 <= value <= 1.0):  # NaN fails too
        raise argparse.ArgumentTypeError(f"{text!r}: needs a share between 0 and 1")
    return value


def integer_in(minimum: int, maximum: int) -> Callable[[str], int]:
    """A type that accepts whole numbers from ``minimum`` to ``maximum`` (a seed must fit numpy's
    and torch's generators; a resample count must fit in memory)."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not a whole number") from None
        if not minimum <= value <= maximum:
            raise argparse.ArgumentTypeError(f"{text!r}: needs a whole number from {minimum} to {maximum}")
        return value

    parse.__name__ = "integer"
    return parse


def device_name(text: str) -> str:
    """``--device``: a name torch parses (``cpu``, ``cuda``, ``cuda:1``), kept as the text given."""
    import torch

    try:
        torch.device(text)
    except (RuntimeError, ValueError):
        raise argparse.ArgumentTypeError(f"{text!r} is not a device: cpu, cuda or cuda:N") from None
    return text


device_name.__name__ = "device"
seed_number = integer_in(0, 2**31 - 1)
thread_count = integer_in(1, 1024)
resample_count = integer_in(0, 100_000)


def add_common_options(p: argparse.ArgumentParser) -> None:
    """``--device``, ``--cache-dir`` and ``--tracking-uri``: where a command computes, caches and logs."""
    p.add_argument("--device", type=device_name, default="cpu", help="cpu | cuda | cuda:N (default cpu)")
    p.add_argument("--cache-dir", type=Path, default=cachepaths.default_cache_dir(),
                   help="datasets and trained models (env TRAJROBUST_CACHE; default .trajrobust_cache)")
    p.add_argument("--tracking-uri", default=os.environ.get("MLFLOW_TRACKING_URI", "sqlite:///mlflow.db"),
                   help="MLflow store (env MLFLOW_TRACKING_URI; default sqlite:///mlflow.db)")


def add_run_options(p: argparse.ArgumentParser, test_attack: bool = True) -> None:
    """What ``bench run`` trains and evaluates; the commands that train as it does share them
    (``test_attack``: with the test attacks, exports and replays)."""
    p.add_argument("--dataset", default="synthetic", help="a registered dataset (bench list datasets)")
    p.add_argument("--root", type=Path, default=None, help="the dataset's folder (real datasets)")
    p.add_argument("--model", default=DEFAULT_PREDICTOR, help="a registered predictor (bench list models; default %(default)s)")
    p.add_argument("--defense", default="original", help="a registered defense (bench list defenses)")
    p.add_argument("--train-attack", default="ade",
                   help="attack to train under (defenses that train under one); others are keyed 'none'")
    if test_attack:
        p.add_argument("--test-attack", default="all", help="NAME[,NAME...] | all (the paper's three) | none")
    p.add_argument("--preset", default="quick", choices=["smoke", "quick", "real", "paper"])
    p.add_argument("--seed", type=seed_number, default=0)
    p.add_argument("--label-fraction", type=fraction, default=None, help="share of semantic labels used in training")
    p.add_argument("--on-error", default="raise", choices=["raise", "skip"], help="malformed dataset files")
    p.add_argument("--splits", default=None, help="train,val,test folder names of a real dataset")
    p.add_argument("--option", action="append", default=[], metavar="KEY=VALUE",
                   help="a defense option (repeatable), e.g. --option mixup_mode=ratio")
    p.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE", dest="overrides",
                   help="override a preset field (repeatable), e.g. --set train.epochs=6 --set sizes.train=400")
    p.add_argument("--tau", type=positive_metres, default=0.5, help="attack success threshold in metres (default 0.5)")
    if test_attack:
        p.add_argument("--export", type=Path, default=None, help="write DIR/<attack>.npz arrays")
        p.add_argument("--replay", type=Path, default=None, metavar="DIR",
                       help="replay DIR/<attack>.npz perturbations (another model's --export) on this run's model")
    p.add_argument("--no-track", action="store_true", help="do not log this run to MLflow")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.add_argument("--threads", type=thread_count, default=None,
                   help="torch threads (default: the preset's fixed count; 1 = bit-identical across processes)")
    p.add_argument("--amp", action="store_true", help="bfloat16 mixed precision for training on CUDA (off by default)")


def parse_options(items: list[str]) -> dict[str, Any]:
    """``--option KEY=VALUE`` items as a dict, each value JSON where it parses."""
    out: dict[str, Any] = {}
    for it in items:
        if "=" not in it:
            raise SystemExit(f"bench: --option needs KEY=VALUE, got {it!r}")
        k, v = it.split("=", 1)
        try:
            out[k] = json.loads(v)
        except json.JSONDecodeError:
            out[k] = v
    return out


def run_config_from_args(args: argparse.Namespace) -> Any:
    """The run configuration ``bench run`` (and every command that trains as it does) makes of its options."""
    from trajrobust.runner import RunConfig, parse_test_attacks

    return RunConfig(dataset=args.dataset, root=args.root, model=args.model, defense=args.defense, train_attack=args.train_attack,
                     test_attacks=parse_test_attacks(args.test_attack), preset=args.preset, seed=args.seed,
                     device=args.device, cache_dir=args.cache_dir, export_dir=getattr(args, "export", None),
                     label_fraction=args.label_fraction, on_error=args.on_error,
                     split_names=tuple(args.splits.split(",")) if args.splits else None,
                     defense_options=parse_options(args.option), success_tau_m=args.tau, progress=not args.quiet,
                     overrides=list(args.overrides), amp=args.amp, threads=args.threads)
