"""Where everything in the cache lives: the one module that knows the cache's layout.

    <cache>/datasets/<dataset>/<split>-<key>.npz|json    built splits (datasets/cache.py)
    <cache>/datasets/<dataset>/limits-<hash>.json         physical limits of a training split
    <cache>/models/<model key>/model.safetensors          trained weights, with per-stage checkpoints
    <cache>/locks/cells/<dataset>-<result key>.lock       a running cell's flock (liveness)
    <cache>/locks/models/<model key>.lock                 a model being trained or loaded
    <cache>/locks/matrix/<pid>-<ns>.lock                  a running ``bench matrix``
    <cache>/submitit/                                     submitit's job folders (default)

The cache is ``--cache-dir``, else ``$TRAJROBUST_CACHE``, else ``.trajrobust_cache``.
"""

from __future__ import annotations

import os
from pathlib import Path

CACHE_ENV = "TRAJROBUST_CACHE"
DEFAULT_CACHE = ".trajrobust_cache"


def default_cache_dir() -> Path:
    return Path(os.environ.get(CACHE_ENV, DEFAULT_CACHE))


def dataset_dir(cache_dir: str | os.PathLike, dataset: str) -> Path:
    return Path(cache_dir) / "datasets" / dataset


def split_files(cache_dir: str | os.PathLike, dataset: str, split: str, key: str) -> tuple[Path, Path]:
    """The arrays (``.npz``) and the metadata (``.json``) of a built split."""
    base = dataset_dir(cache_dir, dataset)
    return base / f"{split}-{key}.npz", base / f"{split}-{key}.json"


def limits_file(cache_dir: str | os.PathLike, dataset: str, key_hash: str) -> Path:
    return dataset_dir(cache_dir, dataset) / f"limits-{key_hash}.json"


def model_dir(cache_dir: str | os.PathLike, model_key: str) -> Path:
    """A trained model's folder: ``model.safetensors`` and its per-stage, per-epoch checkpoints."""
    return Path(cache_dir) / "models" / model_key


def model_weights(cache_dir: str | os.PathLike, model_key: str) -> Path:
    return model_dir(cache_dir, model_key) / "model.safetensors"


def cell_lock(cache_dir: str | os.PathLike, dataset: str, result_key: str) -> Path:
    return Path(cache_dir).resolve() / "locks" / "cells" / f"{dataset}-{result_key}.lock"


def model_lock(cache_dir: str | os.PathLike, model_key: str) -> Path:
    return Path(cache_dir).resolve() / "locks" / "models" / f"{model_key}.lock"


def matrix_lock(cache_dir: str | os.PathLike, pid: int, ns: int) -> Path:
    return Path(cache_dir).resolve() / "locks" / "matrix" / f"{pid}-{ns}.lock"


def submitit_dir(cache_dir: str | os.PathLike) -> Path:
    return Path(cache_dir) / "submitit"
