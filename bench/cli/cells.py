"""The models a per-model command (``bench audit``, ``bench certify``) works on, one Runner each,
trained or loaded as ``bench run`` would, and where each writes its files."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any, Iterator

from trajrobust.cli.args import run_config_from_args


def model_cells(args: argparse.Namespace, folder: str) -> list[tuple[str, str]]:
    """The (defense, train attack) models ``--defense`` / ``--train-attack`` name, each once, in order;
    an ``--out`` that cannot hold them (or cannot be written) fails here, before any training."""
    from trajrobust import matrix as M
    from trajrobust.registry import ATTACKS, DATASETS, DEFENSES

    DATASETS.entry(args.dataset)
    defenses = M.parse_list(args.defense, M.PAPER_DEFENSES, "defense", DEFENSES.names())
    train_attacks = M.parse_list(args.train_attack, M.PAPER_TRAIN_ATTACKS, "attack", ATTACKS.names())
    cells: list[tuple[str, str]] = []
    for d in defenses:
        for ta in (train_attacks if DEFENSES.get(d).uses_train_attack else ["none"]):
            if (d, ta) not in cells:
                cells.append((d, ta))
    if args.out is not None and len(cells) > 1:
        raise ValueError(f"--out names one folder, but {len(cells)} models are given; leave it out "
                         f"(each goes to {folder}/<dataset>/<preset>/<defense>-<train attack>-s<seed>)")
    for defense, train_attack in cells:
        check_out_folder(args.out or default_out(args, defense, train_attack, folder))
    return cells


def cell_runners(args: argparse.Namespace, cells: list[tuple[str, str]]) -> Iterator[tuple[Any, str, str]]:
    """A Runner per model (as ``bench run`` would make it), the dataset loaded once."""
    from trajrobust.runner import Runner

    args.test_attack = "none"
    runner = None
    for defense, train_attack in cells:
        args.defense, args.train_attack = defense, train_attack if train_attack != "none" else "ade"
        fresh = Runner(run_config_from_args(args))
        if runner is not None:
            fresh._sets = runner._sets  # same dataset: built once
        runner = fresh
        yield runner, defense, train_attack


def cell_params(args: argparse.Namespace, cfg: Any, defense: str, train_attack: str, model_key: str) -> dict[str, str]:
    """The MLflow params every per-model run (audit, certify) logs: which model, where."""
    from trajrobust import store

    return {"dataset": args.dataset, "preset": store.preset_label(args.preset, list(args.overrides)),
            "seed": str(cfg.seed), "defense": defense, "train_attack": train_attack, "model": cfg.model,
            "model_key": model_key, "device": str(cfg.device)}


def default_out(args: argparse.Namespace, defense: str, train_attack: str, folder: str) -> Path:
    """``FOLDER/<dataset>/<preset>/<defense>-<train attack>-s<seed>``: one folder per model."""
    return Path(folder) / args.dataset / args.preset / f"{defense}-{train_attack}-s{args.seed}"


def check_out_folder(out: Path) -> None:
    """An output folder the command can write: absent, or a real folder (not a file, not a symlink)."""
    if out.is_symlink():
        raise ValueError(f"--out {out}: is a symlink; the command writes only into a real folder")
    if out.exists() and not out.is_dir():
        raise ValueError(f"--out {out}: is a file, not a folder")
    for parent in out.parents:
        if parent.exists() and not parent.is_dir():
            raise ValueError(f"--out {out}: {parent} is a file, not a folder")
    # made and probed now: a folder that cannot be written (read-only, /proc) must fail before the
    # work, not after an hour of it with a bare errno
    from trajrobust.runner import check_writable_dir

    check_writable_dir(out, "--out", "cannot be written")
