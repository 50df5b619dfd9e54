"""Caching of built splits: first use builds, later uses load (no pickle anywhere).

The key hashes the dataset's name, version, split, options that change the content and the
dataset's own fingerprint of its raw input, so a changed file or adapter version rebuilds.
Files: ``<cache_dir>/datasets/<name>/<split>-<key>.npz`` (scenarios, ``allow_pickle=False``) and
a ``.json`` beside it (limits, report, protocol), each written atomically.
"""

from __future__ import annotations

import json
import warnings
from pathlib import Path
from typing import Any

import numpy as np

from trajrobust.datasets.base import DatasetOptions, ScenarioSet
from trajrobust.datasets.limits import PhysicalLimits
from trajrobust.datasets.raw import gc_paused
from trajrobust.datasets.scenario import cv_ade_of, pack_scenarios, unpack_scenarios
from trajrobust.hashing import stable_hash
from trajrobust.io import atomic_write_bytes, atomic_write_json
from trajrobust.registry import DATASETS
from trajrobust.cachepaths import split_files


def split_cache_key(name: str, split: str, opts: DatasetOptions) -> str:
    ds = DATASETS.get(name)()
    return stable_hash({
        "dataset": name, "version": ds.version, "split": split, "seed": opts.seed,
        "size": opts.sizes.get(split), "sizes": opts.sizes, "on_error": opts.on_error,
        "limits_percentile": opts.limits_percentile, "reference_limits": opts.reference_limits,
        "extra": opts.extra,
        "fingerprint": ds.fingerprint(split, opts),
    })


def cache_paths(name: str, split: str, opts: DatasetOptions) -> tuple[Path, Path, str]:
    key = split_cache_key(name, split, opts)
    npz, meta = split_files(opts.cache_dir, name, split, key)
    return npz, meta, key


def load_split(name: str, split: str, opts: DatasetOptions, *, rebuild: bool = False) -> ScenarioSet:
    """The split ``split`` of dataset ``name``, from the cache when it is there."""
    ds_cls = DATASETS.get(name)
    if split not in ds_cls.splits:
        raise ValueError(f"dataset {name!r} has no split {split!r}; splits: {', '.join(ds_cls.splits)}")
    npz_path, meta_path, key = cache_paths(name, split, opts)
    if not rebuild and npz_path.exists() and meta_path.exists():
        try:
            meta = json.loads(meta_path.read_text())
            with np.load(npz_path, allow_pickle=False) as npz:
                # read each array once: indexing an NpzFile re-reads the array from the zip every time
                scenarios = unpack_scenarios(dict(npz))
            return ScenarioSet(dataset=name, split=split, scenarios=scenarios,
                               limits=PhysicalLimits.from_json(meta["limits"]), dt_s=meta["dt_s"],
                               t_hist=meta["t_hist"], t_fut=meta["t_fut"], has_map=meta["has_map"],
                               cache_key=key, report=meta.get("report", {}))
        except Exception as exc:  # a truncated or garbled cache entry is a miss: move it aside, rebuild
            for p in (npz_path, meta_path):
                if p.exists():
                    p.replace(p.with_name(p.name + ".corrupt"))
            warnings.warn(f"trajrobust: cached split {npz_path} is unreadable ({type(exc).__name__}: "
                          f"{(str(exc).splitlines() or [''])[0][:200]}); moved it aside (.corrupt) and rebuilding it",
                          RuntimeWarning, stacklevel=2)
    with gc_paused():  # building allocates many long-lived objects: no full collections meanwhile
        built = ds_cls().build(split, opts)
        built.cache_key = key
        if "cv_ade_m" not in built.report:  # every split reports its difficulty beside its counts
            built.report = {**built.report, "cv_ade_m": cv_ade_of(built.scenarios)}
        save_split(built, npz_path, meta_path)
    return built


def save_split(s: ScenarioSet, npz_path: Path, meta_path: Path) -> None:
    import io

    buf = io.BytesIO()
    np.savez(buf, **pack_scenarios(s.scenarios))
    atomic_write_bytes(npz_path, buf.getvalue())
    meta: dict[str, Any] = {"dataset": s.dataset, "split": s.split, "limits": s.limits.to_json(), "dt_s": s.dt_s,
                            "t_hist": s.t_hist, "t_fut": s.t_fut, "has_map": s.has_map, "report": s.report,
                            "num_scenarios": len(s.scenarios)}
    atomic_write_json(meta_path, meta)
