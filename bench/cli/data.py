"""``bench data inspect``, ``bench data export`` and ``bench perf data``: look at a real dataset split.

- :func:`inspect_split`: scenarios, skipped files by reason, unusable cases, lateral label counts,
  headway coverage, physical limits, map or not.
- :func:`export_split`: the targets' history and future in the dataset's world frame, with labels,
  as an ``.npz`` (no pickle: strings are fixed-width unicode arrays).
- :func:`perf_data`: scenarios per second for a first parse (fresh cache folder) and for a cached
  reload, each the median of a few repeats.

:func:`add_data_parser` and :func:`add_perf_data_parser` register the argparse subcommands; each
sets ``func`` to a handler taking the parsed arguments and returning an exit code.
"""

from __future__ import annotations

import argparse
import io
import json
import os
import shutil
import statistics
import sys
import tempfile
import time
from collections import Counter
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from trajrobust.api import DatasetOptions, ScenarioSet
from trajrobust.datasets.cache import load_split
from trajrobust.datasets.scenario import LAT_NAMES, cv_ade_of
from trajrobust.cachepaths import CACHE_ENV, DEFAULT_CACHE
from trajrobust.registry import DATASETS


def _options(root: str | Path | None, opts: DatasetOptions | None) -> DatasetOptions:
    opts = opts or DatasetOptions()
    return replace(opts, root=Path(root)) if root is not None else opts


def default_split(dataset: str, root: str | Path | None) -> str:
    """The first of the dataset's splits that has files under ``root`` (else its first split)."""
    ds = DATASETS.get(dataset)()
    if root is not None and hasattr(ds, "available_splits") and Path(root).is_dir():
        have = ds.available_splits(Path(root))
        if have:
            return have[0]
    return ds.splits[0]


# ----------------------------------------------------------------------------------------------
# inspect

def summarize(s: ScenarioSet) -> dict[str, Any]:
    """Label coverage, neighbours, lanes and limits of a loaded split (JSON-able)."""
    n = len(s.scenarios)
    lat = Counter(LAT_NAMES[sc.lat_label] for sc in s.scenarios)
    hw = np.array([sc.headway_s for sc in s.scenarios], np.float64)
    has_hw = np.isfinite(hw)
    with_future = sum(sc.has_future for sc in s.scenarios)
    lanes = [sc.lanes.num_nodes for sc in s.scenarios if sc.lanes is not None]
    report = s.report or {}
    skipped = report.get("skipped_files", [])
    return {
        "dataset": s.dataset, "split": s.split, "scenarios": n, "with_future": int(with_future),
        "files": {"total": report.get("files_total"), "read": report.get("files_read")},
        "sampling": report.get("sampling"),  # how a size cap drew the scenarios (None: the whole split)
        "cv_ade_m": report.get("cv_ade_m", cv_ade_of(s.scenarios)),  # difficulty beside the counts
        "skipped": {"count": len(skipped), "by_reason": dict(Counter(x["kind"] for x in skipped)),
                    "files": skipped},
        "unusable": report.get("unusable", {}),
        "lateral": {name: int(lat.get(name, 0)) for name in ("forward", "left", "right", "none")},
        "headway": {"labelled": int(has_hw.sum()), "share": float(has_hw.mean()) if n else 0.0,
                    "median_s": float(np.median(hw[has_hw])) if has_hw.any() else None},
        "neighbours_mean": float(np.mean([sc.nbr_hist_xy_m.shape[0] for sc in s.scenarios])) if n else 0.0,
        "has_map": bool(s.has_map), "scenarios_with_map": len(lanes),
        "lane_nodes_mean": float(np.mean(lanes)) if lanes else 0.0,
        "dt_s": s.dt_s, "t_hist": s.t_hist, "t_fut": s.t_fut,
        "limits": {**s.limits.as_dict(), "source": s.limits.source},
        "cache_key": s.cache_key,
    }


def inspect_split(dataset: str, root: str | Path | None, split: str | None = None,
                  opts: DatasetOptions | None = None) -> dict[str, Any]:
    """Load (or build and cache) ``dataset``/``split`` and summarise it; see :func:`summarize`."""
    opts = _options(root, opts)
    split = split or default_split(dataset, opts.root)
    info = summarize(load_split(dataset, split, opts))
    info["root"] = str(opts.root) if opts.root is not None else None
    return info


def print_inspect(info: dict[str, Any], stream=None) -> None:
    out = stream or sys.stdout
    w = lambda s="": print(s, file=out)  # noqa: E731
    w(f"{info['dataset']} / {info['split']}  (root {info.get('root')})")
    f = info["files"]
    skipped = info["skipped"]["count"]  # files_read counts every file parsed, skipped ones too
    w(f"  scenarios        {info['scenarios']} ({info['with_future']} with a future) from "
      f"{(f.get('read') or 0) - skipped} of {f.get('total')} files" + (f" ({skipped} skipped)" if skipped else ""))
    samp = info.get("sampling")
    if samp:
        w(f"  drawn            cap {samp['cap']}, stratified by file: scenarios from {samp['files_with_scenarios']} "
          f"of {f.get('total')} files ({samp['rule']})")
    if info.get("cv_ade_m") is not None:
        w(f"  constant vel.    ADE {info['cv_ade_m']:.3f} m (mean velocity of the last 0.5 s)")
    w(f"  protocol         {info['t_hist']} history + {info['t_fut']} future, dt {info['dt_s']:.4f} s")
    sk = info["skipped"]
    w(f"  skipped files    {sk['count']}" + (f"  {sk['by_reason']}" if sk["count"] else ""))
    for x in sk["files"][:10]:
        w(f"    {x['message']}")
    if sk["count"] > 10:
        w(f"    ... and {sk['count'] - 10} more")
    w(f"  unusable         {sum(info['unusable'].values())}")
    for reason, c in sorted(info["unusable"].items()):
        w(f"    {c} x {reason}")
    lat = info["lateral"]
    w(f"  lateral labels   forward {lat['forward']}, left {lat['left']}, right {lat['right']}, none {lat['none']}")
    hw = info["headway"]
    med = f", median {hw['median_s']:.2f} s" if hw["median_s"] is not None else ""
    w(f"  headway labels   {hw['labelled']} ({100 * hw['share']:.1f}%{med})")
    w(f"  neighbours       {info['neighbours_mean']:.1f} per scenario")
    w(f"  map              {'yes' if info['has_map'] else 'no'} ({info['scenarios_with_map']} scenarios, "
      f"{info['lane_nodes_mean']:.0f} lane nodes on average)")
    lim = info["limits"]
    w(f"  physical limits  speed {lim['speed']:.2f} m/s, lon acc {lim['lon_acc']:.2f}, lat acc {lim['lat_acc']:.2f} "
      f"m/s^2, lon jerk {lim['lon_jerk']:.2f}, lat jerk {lim['lat_jerk']:.2f} m/s^3")
    w(f"                   ({lim['source']})")


# ----------------------------------------------------------------------------------------------
# export

def export_arrays(s: ScenarioSet) -> dict[str, np.ndarray]:
    """The arrays ``bench data export`` writes (world frame; NaN future where a split has none)."""
    n = len(s.scenarios)
    return {
        "scenario_id": np.array([sc.scenario_id for sc in s.scenarios], dtype=np.str_),
        "hist": np.stack([sc.hist_xy_m for sc in s.scenarios]) if n else np.zeros((0, s.t_hist, 2)),
        "fut": np.stack([sc.fut_xy_m for sc in s.scenarios]) if n else np.zeros((0, s.t_fut, 2)),
        "lat_label": np.array([sc.lat_label for sc in s.scenarios], np.int64),
        "headway": np.array([sc.headway_s for sc in s.scenarios], np.float64),
        "dt": np.array(s.dt_s, np.float64),
    }


def export_split(dataset: str, root: str | Path | None, split: str | None, opts: DatasetOptions | None,
                 out: Path) -> dict[str, Any]:
    """Write ``out`` (.npz): scenario_id, hist (N, T_hist, 2), fut (N, T_fut, 2), lat_label, headway, dt."""
    from trajrobust.io import atomic_write_bytes

    opts = _options(root, opts)
    split = split or default_split(dataset, opts.root)
    s = load_split(dataset, split, opts)
    arrays = export_arrays(s)
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    out = Path(out)
    atomic_write_bytes(out, buf.getvalue())
    return {"dataset": dataset, "split": split, "out": str(out), "scenarios": len(s.scenarios),
            "with_future": int(sum(sc.has_future for sc in s.scenarios)), "dt": s.dt_s}


# ----------------------------------------------------------------------------------------------
# perf

def perf_data(dataset: str, root: str | Path | None, split: str | None = None, opts: DatasetOptions | None = None,
              repeats: int = 3) -> dict[str, Any]:
    """Scenarios per second: first parse (into a fresh cache folder each time) and cached reload.

    Each figure is the median over ``repeats`` runs of wall time. ``workers`` is the number of
    parsing processes the first parse used; ``first_parse_per_core`` is scenarios/s divided by it.
    ``first_parse_per_cpu_s`` is scenarios per CPU-second (this process and its finished worker
    processes, user + system): a per-core figure that other load on the machine does not lower.
    """
    opts = _options(root, opts)
    split = split or default_split(dataset, opts.root)
    tmp = Path(tempfile.mkdtemp(prefix="trajrobust-perf-"))
    first, first_cpu, reload, n = [], [], [], 0

    def cpu() -> float:
        t = os.times()
        return t.user + t.system + t.children_user + t.children_system

    try:
        for r in range(repeats):
            o = replace(opts, cache_dir=tmp / f"run{r}")
            t0, c0 = time.perf_counter(), cpu()
            s = load_split(dataset, split, o)
            first.append(time.perf_counter() - t0)
            first_cpu.append(cpu() - c0)
            n = len(s.scenarios)
            files = (s.report or {}).get("files_read", 0)
            t0 = time.perf_counter()
            s2 = load_split(dataset, split, o)
            reload.append(time.perf_counter() - t0)
            if len(s2.scenarios) != n:
                raise RuntimeError("cached reload returned a different number of scenarios")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    workers = int((s.report or {}).get("workers", 1))
    t_first, t_reload, c_first = statistics.median(first), statistics.median(reload), statistics.median(first_cpu)
    return {"dataset": dataset, "split": split, "scenarios": n, "files": files, "repeats": repeats,
            "workers": workers, "cpu_count": os.cpu_count(),
            "first_parse_s": t_first, "reload_s": t_reload,
            "first_parse_scen_per_s": n / t_first if t_first > 0 else float("inf"),
            "first_parse_per_core": n / t_first / workers if t_first > 0 else float("inf"),
            "first_parse_cpu_s": c_first, "first_parse_per_cpu_s": n / c_first if c_first > 0 else float("inf"),
            "reload_scen_per_s": n / t_reload if t_reload > 0 else float("inf"),
            "reload_speedup": t_first / t_reload if t_reload > 0 else float("inf"),
            "first_parse_runs_s": first, "reload_runs_s": reload}


def print_perf(r: dict[str, Any], stream=None) -> None:
    out = stream or sys.stdout
    print(f"{r['dataset']} / {r['split']}: {r['scenarios']} scenarios from {r['files']} files, "
          f"median of {r['repeats']}", file=out)
    print(f"  first parse   {r['first_parse_s']:.3f} s  {r['first_parse_scen_per_s']:.1f} scenarios/s "
          f"({r['workers']} worker process(es): {r['first_parse_per_core']:.1f} per core; "
          f"{r['first_parse_per_cpu_s']:.1f} per CPU-second)", file=out)
    print(f"  cached reload {r['reload_s']:.3f} s  {r['reload_scen_per_s']:.1f} scenarios/s "
          f"({r['reload_speedup']:.1f}x faster)", file=out)


# ----------------------------------------------------------------------------------------------
# argparse

def _split_options(p: argparse.ArgumentParser, *, out: bool = False) -> None:
    p.add_argument("--dataset", required=True, help="dataset name (bench list datasets)")
    p.add_argument("--root", type=Path, default=None, help="the dataset's root folder, in its own layout")
    p.add_argument("--split", default=None, help="split name (default: the first one present under --root)")
    if out:
        p.add_argument("--out", type=Path, required=True, help="output .npz file")
    p.add_argument("--on-error", choices=("raise", "skip"), default="raise",
                   help="malformed files: stop with an error (raise) or skip and list them (skip)")
    p.add_argument("--cache-dir", type=Path, default=Path(os.environ.get(CACHE_ENV, DEFAULT_CACHE)),
                   help=f"cache folder (default: ${CACHE_ENV} or {DEFAULT_CACHE})")
    p.add_argument("--max-scenarios", type=int, default=None, help="cap on the split's scenarios (a keyed draw stratified by file)")
    p.add_argument("--json", action="store_true", help="print JSON instead of text")


def options_from_args(args: argparse.Namespace) -> DatasetOptions:
    split = args.split or default_split(args.dataset, args.root)
    return DatasetOptions(root=args.root, on_error=args.on_error, cache_dir=Path(args.cache_dir),
                          sizes={split: args.max_scenarios} if args.max_scenarios else {})


def _emit(obj: dict[str, Any]) -> None:
    print(json.dumps(obj, indent=1, sort_keys=True, default=str))


def cmd_inspect(args: argparse.Namespace) -> int:
    info = inspect_split(args.dataset, args.root, args.split, options_from_args(args))
    _emit(info) if args.json else print_inspect(info)
    return 0


def cmd_export(args: argparse.Namespace) -> int:
    info = export_split(args.dataset, args.root, args.split, options_from_args(args), args.out)
    _emit(info) if args.json else print(f"wrote {info['out']}: {info['scenarios']} scenarios "
                                        f"({info['with_future']} with a future), dt {info['dt']:.4f} s")
    return 0


def cmd_perf_data(args: argparse.Namespace) -> int:
    r = perf_data(args.dataset, args.root, args.split, options_from_args(args), repeats=args.repeats)
    _emit(r) if args.json else print_perf(r)
    return 0


def add_data_parser(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Register ``data inspect`` and ``data export`` on the top-level subparsers."""
    data = subparsers.add_parser("data", help="inspect or export a dataset split")
    sub = data.add_subparsers(dest="data_command", required=True)
    p = sub.add_parser("inspect", help="scenarios, skipped files, labels, limits, map of a split")
    _split_options(p)
    p.set_defaults(func=cmd_inspect)
    p = sub.add_parser("export", help="targets' history/future and labels of a split as .npz")
    _split_options(p, out=True)
    p.set_defaults(func=cmd_export)
    return data


def add_perf_data_parser(perf_subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Register ``perf data`` on the ``perf`` command's subparsers."""
    p = perf_subparsers.add_parser("data", help="scenarios/s of a first parse and of a cached reload")
    _split_options(p)
    p.add_argument("--repeats", type=int, default=3, help="runs per figure (median)")
    p.set_defaults(func=cmd_perf_data)
    return p
