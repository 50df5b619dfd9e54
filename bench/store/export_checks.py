"""What a run export (``bench tables --export-runs``; :mod:`trajrobust.store.source`) must hold
before any table is built from it: each file of the right kind and shape, every number finite where
it must be, and the manifest's claims true of the files. Every error is one line naming the file and
the record, so a hand-made or damaged export is refused, never half-read or read as something else."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from trajrobust.store.audit_records import MANIFEST_KEY as AUDIT_RECORDS
from trajrobust.store.certify_records import CERTIFY
from trajrobust.store.schema import TRANSFER_ROW_FIELDS

#: files every export lists in its manifest (and so hashes); ``audits.json``, ``certified.json`` and
#: ``transfers.json`` are optional
REQUIRED_FILES = ("runs.parquet", "configs.json", "exports.npz", "matrix_runs.json")
RUN_COLUMNS = ("run_id", "dataset", "preset", "seed", "defense", "train_attack", "test_attacks", "result_key",
               "model_key", "end_time")
RECORD_COLUMNS = ("run_id", "scenario_id", "attack")


def read_json(path: Path, kind: type, what: str) -> Any:
    """``path``'s JSON, which must be a ``kind`` (dict or list); one line naming the file otherwise."""
    try:
        obj = json.loads(path.read_bytes().decode("utf-8"))
    except UnicodeDecodeError:
        raise ValueError(f"{path}: not UTF-8 text") from None
    except json.JSONDecodeError as exc:
        raise ValueError(f"{path}: not JSON ({exc.msg} at line {exc.lineno}, column {exc.colno})") from None
    except RecursionError:
        raise ValueError(f"{path}: nested too deeply to be {what}") from None
    if not isinstance(obj, kind):
        raise ValueError(f"{path}: {what} must be a JSON {'object' if kind is dict else 'array'}, "
                         f"not {type(obj).__name__}")
    return obj


def check_manifest(manifest: dict[str, Any], mpath: Path, fmt: str) -> None:
    """The manifest's format, and its maps (files, records, audit and certify records) of names of
    this folder's files only, every one of them hashed."""
    if manifest.get("format") != fmt:
        raise ValueError(f"{mpath}: format {manifest.get('format')!r}, expected {fmt!r}")
    maps = ("records", AUDIT_RECORDS, CERTIFY.manifest_key)
    for key in ("files", *maps):
        table = manifest.get(key, {})
        if not isinstance(table, dict) or not all(isinstance(k, str) and isinstance(v, str) for k, v in table.items()):
            raise ValueError(f"{mpath}: {key!r} must map names to strings")
    listed = [name for key in maps for name in manifest.get(key, {}).values()]
    for name in [*manifest.get("files", {}), *listed]:
        if Path(name).name != name or name in ("", ".", ".."):  # one file of this folder, never a path out
            raise ValueError(f"{mpath}: {name!r} is not a file name of this folder")
    files = manifest.get("files", {})
    absent = [f for f in REQUIRED_FILES if f not in files]
    unhashed = sorted(set(listed) - set(files))
    if absent or unhashed:  # a file the manifest does not hash would be read unchecked
        raise ValueError(f"{mpath}: 'files' does not list {', '.join(absent + unhashed)}; an export hashes "
                         "every file it holds (write it with bench tables --export-runs)")


def check_runs(df: pd.DataFrame, path: Path, manifest: dict[str, Any]) -> None:
    """runs.parquet: the columns the tables read, whole-number seeds, finite metrics, and the
    manifest's preset, datasets and run count."""
    missing = [c for c in RUN_COLUMNS if c not in df.columns]
    if missing:
        raise ValueError(f"{path}: no column {', '.join(missing)} (not a bench tables export)")
    for c in ("run_id", "dataset", "preset", "defense", "train_attack", "test_attacks", "model_key"):
        bad = [i for i, v in enumerate(df[c]) if not isinstance(v, str) or not v]
        if bad:
            raise ValueError(f"{path}: row {bad[0]}: {c} must be a non-empty string, got {df[c].iloc[bad[0]]!r}")
    seeds = pd.to_numeric(df["seed"], errors="coerce")
    bad = np.nonzero(~np.isfinite(seeds.to_numpy(float)) | (seeds.to_numpy(float) % 1 != 0) | (seeds < 0))[0]
    if len(bad):
        raise ValueError(f"{path}: row {bad[0]} (run {df['run_id'].iloc[bad[0]]}): seed {str(df['seed'].iloc[bad[0]])!r} "
                         "is not a whole number >= 0")
    if df["run_id"].duplicated().any():
        raise ValueError(f"{path}: run {df['run_id'][df['run_id'].duplicated()].iloc[0]} appears twice")
    for c in (c for c in df.columns if str(c).startswith("v1/")):
        vals = pd.to_numeric(df[c], errors="coerce")
        if (vals.isna() & df[c].notna()).any():
            i = int(np.nonzero((vals.isna() & df[c].notna()).to_numpy())[0][0])
            raise ValueError(f"{path}: run {df['run_id'].iloc[i]}: metric {c} is {df[c].iloc[i]!r}, not a number")
        if np.isinf(vals.to_numpy(float)).any():
            i = int(np.nonzero(np.isinf(vals.to_numpy(float)))[0][0])
            raise ValueError(f"{path}: run {df['run_id'].iloc[i]}: metric {c} is infinite")
    claims = {"runs": len(df), "datasets": sorted(set(df["dataset"])),
              "preset": sorted({str(p).split("[", 1)[0] for p in df["preset"]})}
    if "runs" in manifest and manifest["runs"] != claims["runs"]:
        raise ValueError(f"{path}: {claims['runs']} runs, the manifest says {manifest['runs']!r}")
    if "datasets" in manifest and sorted(manifest["datasets"] or []) != claims["datasets"]:
        raise ValueError(f"{path}: runs of {claims['datasets']}, the manifest says {manifest['datasets']!r}")
    if "preset" in manifest and manifest["preset"] is not None and [str(manifest["preset"])] != claims["preset"]:
        raise ValueError(f"{path}: runs of preset(s) {claims['preset']}, the manifest says {manifest['preset']!r}")


def check_configs(configs: dict[str, Any], path: Path, run_ids: list[str]) -> None:
    """configs.json: one object per run, whose ``spec`` (when present) and its budget are objects."""
    for rid in run_ids:
        c = configs.get(rid)
        if not isinstance(c, dict):
            raise ValueError(f"{path}: run {rid}: no configuration object (got {type(c).__name__})")
        spec = c.get("spec")
        if not isinstance(spec, dict):
            raise ValueError(f"{path}: run {rid}: 'spec' must be an object, not {type(spec).__name__}")
        for key in ("eval_budget", "preset", "train_budget", "limits"):
            if spec.get(key) is not None and not isinstance(spec[key], dict):
                raise ValueError(f"{path}: run {rid}: spec.{key} must be an object or null, not {spec[key]!r:.60}")


def check_matrix_runs(runs: list[Any], path: Path) -> None:
    for i, m in enumerate(runs):
        if not isinstance(m, dict):
            raise ValueError(f"{path}: entry {i} must be an object, not {type(m).__name__}")
        for key in ["wall_seconds", "cells_wall_seconds"] + sorted(k for k in m if str(k).startswith("v1/")):
            v = m.get(key)
            if v is not None and (isinstance(v, bool) or not isinstance(v, (int, float)) or not np.isfinite(v)):
                raise ValueError(f"{path}: entry {i}: {key} must be a finite number, got {v!r:.60}")


def check_digests(digests: dict[str, Any], path: Path) -> None:
    """model key -> a SHA-256 in hex, or null."""
    for key, digest in digests.items():
        if digest is not None and not (isinstance(digest, str) and len(digest) == 64
                                       and all(ch in "0123456789abcdef" for ch in digest)):
            raise ValueError(f"{path}: model {key}: {digest!r} is not a SHA-256 in hex (or null)")


def check_transfers(transfers: list[Any], path: Path) -> None:
    """Each entry: dataset, preset and models strings, an integer seed, and a ``doc`` whose rows
    carry every field of :data:`trajrobust.store.schema.TRANSFER_ROW_FIELDS` with finite numbers."""
    for i, t in enumerate(transfers):
        if not isinstance(t, dict) or not all(isinstance(t.get(k), str) for k in ("dataset", "preset", "models")) \
                or not isinstance(t.get("seed"), int):
            raise ValueError(f"{path}: entry {i} must be an object with dataset, preset and models strings and a seed")
        keys = t["doc"].get("model_keys") if isinstance(t.get("doc"), dict) else None
        if not isinstance(keys, dict) or not keys or not all(isinstance(k, str) and isinstance(v, str)
                                                             for k, v in keys.items()):
            raise ValueError(f"{path}: entry {i}: doc.model_keys must map each predictor to its model key")
        rows = t.get("doc", {}).get("rows") if isinstance(t.get("doc"), dict) else None
        if not isinstance(rows, list) or not rows:
            raise ValueError(f"{path}: entry {i}: 'doc' must be an object with a list of rows")
        for j, row in enumerate(rows):
            missing = [k for k in TRANSFER_ROW_FIELDS if k not in row] if isinstance(row, dict) else list(TRANSFER_ROW_FIELDS)
            if missing:
                raise ValueError(f"{path}: entry {i}, row {j}: no {', '.join(missing)}")
            bad = [k for k in TRANSFER_ROW_FIELDS[:4] if not isinstance(row[k], str)]
            if bad or not isinstance(row["n"], int):
                raise ValueError(f"{path}: entry {i}, row {j}: {', '.join(bad) or 'n'} must be "
                                 f"{'strings' if bad else 'a whole number'}")
            bad = [k for k in TRANSFER_ROW_FIELDS[5:] if not isinstance(row[k], (int, float)) or not np.isfinite(row[k])]
            if bad:
                raise ValueError(f"{path}: entry {i}, row {j}: {', '.join(bad)} must be finite numbers")


def check_audits(audits: list[Any], path: Path) -> None:
    for i, a in enumerate(audits):
        if not isinstance(a, dict) or not all(isinstance(a.get(k), str) for k in ("dataset", "preset", "defense")):
            raise ValueError(f"{path}: entry {i} must be an object with dataset, preset and defense strings")
        if not isinstance(a.get("doc"), dict):
            raise ValueError(f"{path}: entry {i}: 'doc' must be an object")


def check_records(df: pd.DataFrame, path: Path) -> None:
    missing = [c for c in RECORD_COLUMNS if c not in df.columns]
    if missing:
        raise ValueError(f"{path}: no column {', '.join(missing)} (not a bench tables export)")
    for c in df.columns:
        if c in RECORD_COLUMNS or df[c].dtype.kind != "f":
            continue
        inf = np.isinf(df[c].to_numpy())
        if inf.any():
            i = int(np.nonzero(inf)[0][0])
            raise ValueError(f"{path}: row {i} (run {df['run_id'].iloc[i]}, scenario {df['scenario_id'].iloc[i]}): "
                             f"{c} is infinite")


#: per exported attack: array -> (dimensions, last size or None); the first size is the scenarios'
EXPORT_ARRAYS = {"hist": (3, 2), "adv_hist": (3, 2), "fut": (3, 2), "pred_benign": (3, 2), "pred_adv": (3, 2),
                 "theta": (1, None)}


def check_export(arrays: dict[str, np.ndarray], path: Path, key: str) -> None:
    """One run and attack's example arrays (``key`` = run/attack): string ids, float arrays of one
    scenario count and the right shapes, finite histories and predictions."""
    ids = arrays.get("scenario_id")
    if ids is None or ids.ndim != 1 or ids.dtype.kind != "U":
        raise ValueError(f"{path}: {key}/scenario_id must be a 1-D array of strings")
    for name, (ndim, last) in EXPORT_ARRAYS.items():
        a = arrays.get(name)
        if a is None:
            raise ValueError(f"{path}: {key} has no {name} array")
        if a.dtype.kind != "f" or a.ndim != ndim or a.shape[0] != len(ids) or (last and a.shape[-1] != last):
            raise ValueError(f"{path}: {key}/{name} has dtype {a.dtype} and shape {a.shape}; expected floats of "
                             f"shape ({len(ids)}, ...{', ' + str(last) if last else ''})")
        if name != "theta" and not np.isfinite(a).all():
            raise ValueError(f"{path}: {key}/{name} holds non-finite values")
    for a, b in (("hist", "adv_hist"), ("fut", "pred_benign"), ("fut", "pred_adv")):
        if arrays[a].shape != arrays[b].shape:
            raise ValueError(f"{path}: {key}/{b} has shape {arrays[b].shape}, {a} {arrays[a].shape}")
