"""Argoverse 1 Motion Forecasting adapter (Chang et al., CVPR 2019; docs/DATASETS.md).

Layout: ``<root>/{train,val,test_obs,forecasting_sample}/data/<sequence id>.csv`` and, optionally,
``<root>/map_files/pruned_argoverse_{MIA_10316,PIT_10314}_vector_map.xml``.

Protocol (docs/METHOD.md §1): 50 frames, 20 observed + 30 future. The frame index is the rank
of the sorted unique TIMESTAMP (the real step varies from 0.09 to 0.135 s, so never
(t - t0) / 0.1); ``dt_s`` is the scenario's mean step. The target is the AGENT track; there is no
heading column, so ``heading_rad`` is NaN (the frame heading comes from the last displacement).
Neighbours: every other track (AV and OTHERS) present at the last observed frame, as LaneGCN,
with validity masks over the 20 history frames. ``test_obs`` holds the first 20 frames only: its
futures are NaN and it has no labels.

Lane graph, when the city's vector map is there: lanes with a centreline point within
``opts.extra["map_radius_m"]`` (default 80 m) of the target's last observed position **(ours)**,
one node per segment between consecutive ``nd`` points, predecessor/successor links from the
``predecessor``/``successor`` tags (to lanes inside the crop), left/right from
``l_neighbor_id``/``r_neighbor_id``, turn one-hot from ``turn_direction``, control from
``has_traffic_control``, intersection from ``is_intersection``; ``num_scales`` dilations
(``opts.extra["num_scales"]``, default 6). Without map files the scenarios are map-free (a warning
says so once per build).

Physical limits: the AGENT and AV tracks (the only tracks known to be vehicles), each resampled
linearly in time to its own mean step, since finite differences need a constant step **(ours)**.
"""

from __future__ import annotations

import logging
import warnings
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from trajrobust.datasets.adapter import FileDataset
from trajrobust.datasets.argoverse1_map import DEFAULT_MAP_RADIUS_M, crop_lane_graph, load_vector_map, map_files
from trajrobust.datasets.base import DatasetOptions, register_dataset
from trajrobust.datasets.checks import finite_or_error, first_duplicate, plausible_or_error, text_or_error
from trajrobust.datasets.fingerprint import fingerprint_files
from trajrobust.datasets.labels import headway_label, lateral_label
from trajrobust.datasets.raw import DatasetFormatError, FileResult, ParseOutcome, list_files, parse_number, row_to_line
from trajrobust.datasets.scenario import Scenario

log = logging.getLogger(__name__)

T_HIST, T_FUT = 20, 30
NOMINAL_DT_S = 0.1
COLUMNS = ("TIMESTAMP", "TRACK_ID", "OBJECT_TYPE", "X", "Y", "CITY_NAME")
FLOAT_COLUMNS = ("TIMESTAMP", "X", "Y")
OBJECT_TYPES = ("AV", "AGENT", "OTHERS")


@dataclass(frozen=True)
class Context:
    root: Path
    has_future: bool
    lanes: bool
    num_scales: int
    map_radius_m: float
    maps: tuple[tuple[str, str], ...]  # (city, xml path)


# ----------------------------------------------------------------------------------------------
# CSV

def _diagnose(path: Path, text: str, header: list[str]) -> None:
    """Find the first malformed line of a CSV the fast reader rejected, and raise for it."""
    idx = {c: header.index(c) for c in COLUMNS}
    for lineno, line in enumerate(text.splitlines(), start=1):
        if lineno == 1 or not line.strip():
            continue
        cells = line.split(",")
        if len(cells) != len(header):
            raise DatasetFormatError(path, lineno, f"{len(cells)} fields, expected {len(header)} ({','.join(header)})",
                                     kind="wrong field count")
        for col in FLOAT_COLUMNS:
            parse_number(path, lineno, col, cells[idx[col]])
        for col in ("TRACK_ID", "OBJECT_TYPE", "CITY_NAME"):
            if not cells[idx[col]]:
                raise DatasetFormatError(path, lineno, f"column {col} is empty", kind="missing value")


def read_csv(path: Path) -> dict[str, Any]:
    """Read and check one scenario CSV; returns per-row arrays (codes for the string columns)."""
    import pyarrow as pa
    import pyarrow.csv as pacsv

    data = path.read_bytes()
    text_or_error(path, data, "an Argoverse 1 scenario CSV")
    text_head = data[:data.find(b"\n")] if b"\n" in data else data
    header = text_head.decode("utf-8-sig", "replace").strip().split(",")
    for col in COLUMNS:
        if col not in header:
            raise DatasetFormatError(path, 1, f"missing column {col!r} (header: {','.join(header)}; expected "
                                     f"{','.join(COLUMNS)})", kind="missing column")
    if not data[len(text_head):].strip():
        raise DatasetFormatError(path, None, "header only: the file has no data rows", kind="no rows")
    dict_t = pa.dictionary(pa.int32(), pa.string())
    types = {"TIMESTAMP": pa.float64(), "X": pa.float64(), "Y": pa.float64(), "TRACK_ID": dict_t,
             "OBJECT_TYPE": dict_t, "CITY_NAME": dict_t}
    try:
        # one block for the whole file: one dictionary per string column
        table = pacsv.read_csv(pa.BufferReader(data),
                               read_options=pacsv.ReadOptions(use_threads=False, block_size=len(data) + 1),
                               convert_options=pacsv.ConvertOptions(column_types=types, include_columns=list(COLUMNS)))
    except (pa.ArrowInvalid, pa.ArrowTypeError) as exc:
        _diagnose(path, data.decode("utf-8", "replace"), header)
        raise DatasetFormatError(path, None, f"unreadable CSV ({exc})", kind="unparsable") from None
    line = lambda i: row_to_line(path, i, header_lines=1)  # noqa: E731  (only called on errors)
    for col in COLUMNS:
        if table.column(col).null_count:
            import pyarrow.compute as pc

            i = int(np.argmax(pc.is_null(table.column(col)).to_numpy(zero_copy_only=False)))
            ln = line(i)
            cell = data.decode("utf-8", "replace").splitlines()[ln - 1].split(",")[header.index(col)]
            raise DatasetFormatError(path, ln, f"column {col} has a missing value ({cell!r})",
                                     kind="NaN or inf" if cell.lower() in ("nan", "-nan") else "missing value")
    cols = {c: table.column(c).to_numpy() for c in FLOAT_COLUMNS}
    for c in FLOAT_COLUMNS:
        finite_or_error(cols[c], path, c, line)

    def codes(col: str) -> tuple[np.ndarray, list[str]]:
        arr = table.column(col).combine_chunks()
        return arr.indices.to_numpy(zero_copy_only=False).astype(np.int64), arr.dictionary.to_pylist()

    track, track_ids = codes("TRACK_ID")
    plausible_or_error(np.stack([cols["X"], cols["Y"]], axis=1), track, cols["TIMESTAMP"], path, line)
    otype, otype_names = codes("OBJECT_TYPE")
    bad_types = [k for k, v in enumerate(otype_names) if v not in OBJECT_TYPES]
    if bad_types:
        i = int(np.argmax(np.isin(otype, bad_types)))
        raise DatasetFormatError(path, line(i), f"OBJECT_TYPE {otype_names[otype[i]]!r} is not one of "
                                 f"{', '.join(OBJECT_TYPES)}", kind="bad value")
    city, cities = codes("CITY_NAME")
    if len(cities) > 1:
        i = int(np.argmax(city != city[0]))
        raise DatasetFormatError(path, line(i), f"CITY_NAME {cities[city[i]]!r} differs from {cities[city[0]]!r} "
                                 f"(one city per file)", kind="bad value")
    return {"ts": cols["TIMESTAMP"], "xy": np.stack([cols["X"], cols["Y"]], axis=1), "track": track,
            "track_ids": track_ids, "type": np.array(otype_names, dtype=object)[otype] if len(otype) else
            np.array([], object), "city": cities[0] if cities else "", "line": line}


def init_maps(ctx: Context) -> None:
    if ctx.lanes:
        for _, path in ctx.maps:
            load_vector_map(Path(path))


# ----------------------------------------------------------------------------------------------
# One scenario

def _runs(valid: np.ndarray) -> list[tuple[int, int]]:
    edges = np.diff(np.concatenate([[0], valid.astype(np.int8), [0]]))
    return list(zip(np.nonzero(edges == 1)[0], np.nonzero(edges == -1)[0]))


def resample_uniform(t: np.ndarray, xy: np.ndarray) -> tuple[np.ndarray, float]:
    """A track sampled at irregular times ``t`` -> the same number of points at its mean step.

    Finite differences need a constant step; dividing irregular displacements (0.09-0.135 s) by
    the mean step would invent accelerations of tens of m/s^2, so positions are interpolated
    linearly in time onto the uniform grid first (ours).
    """
    n = len(t)
    step = float((t[-1] - t[0]) / (n - 1))
    grid = t[0] + step * np.arange(n)
    grid[-1] = t[-1]  # no extrapolation from rounding
    return np.stack([np.interp(grid, t, xy[:, 0]), np.interp(grid, t, xy[:, 1])], axis=1), step


def parse(path: Path, ctx: Context) -> FileResult:
    """One scenario CSV -> at most one Scenario; see the module docstring."""
    res = FileResult(unusable=Counter())
    c = read_csv(path)
    uniq_ts, frame = np.unique(c["ts"], return_inverse=True)
    n_tr, n_f = len(c["track_ids"]), len(uniq_ts)
    dup = first_duplicate(c["track"] * n_f + frame)
    if dup is not None:
        raise DatasetFormatError(path, c["line"](dup[1]), f"duplicate (TIMESTAMP {c['ts'][dup[1]]!r}, TRACK_ID "
                                 f"{c['track_ids'][c['track'][dup[1]]]!r}), first at line {c['line'](dup[0])}",
                                 kind="duplicate")
    agents = np.unique(c["track"][c["type"] == "AGENT"])
    if agents.size != 1:
        raise DatasetFormatError(path, None, "no target: no AGENT row" if agents.size == 0 else
                                 f"{agents.size} AGENT tracks, expected one", kind="no target")
    agent = int(agents[0])
    pos = np.full((n_tr, n_f, 2), np.nan)
    pos[c["track"], frame] = c["xy"]
    # per-track type from its first row
    first_row = np.unique(c["track"], return_index=True)[1]
    ttype = c["type"][first_row]
    for k in np.nonzero(np.isin(ttype, ("AGENT", "AV")))[0]:  # limit tracks
        for a, b in _runs(np.isfinite(pos[k, :, 0])):
            if b - a >= 4:
                xy, step = resample_uniform(uniq_ts[a:b], pos[k, a:b])
                res.tracks.append(xy)
                res.dts.append(step)
    need = T_HIST + T_FUT if ctx.has_future else T_HIST
    if n_f < need:
        res.unusable[f"fewer than {need} timestamps" + (" (no complete future)" if n_f >= T_HIST else "")] += 1
        return res
    hist = pos[agent, :T_HIST]
    if not np.isfinite(hist).all():
        res.unusable["target not observed at every history frame"] += 1
        return res
    if ctx.has_future:
        fut = pos[agent, T_HIST:T_HIST + T_FUT].copy()
        if not np.isfinite(fut).all():
            res.unusable["target has no complete future"] += 1
            return res
    else:
        fut = np.full((T_FUT, 2), np.nan)
    dt = float((uniq_ts[need - 1] - uniq_ts[0]) / (need - 1))
    nbr = np.nonzero((np.arange(n_tr) != agent) & np.isfinite(pos[:, T_HIST - 1, 0]))[0]
    nbr_xy = pos[nbr, :T_HIST]
    nbr_valid = np.isfinite(nbr_xy[..., 0])
    nbr_xy = np.where(nbr_valid[..., None], nbr_xy, 0.0)
    lat, hw = -1, float("nan")
    if ctx.has_future:
        lat = lateral_label(hist, fut)
        hw = headway_label(hist, dt, nbr_xy[:, -1], nbr_valid[:, -1])  # AV1 has no vehicle type: all count
    lanes = None
    maps = dict(ctx.maps)
    if ctx.lanes and c["city"] in maps:
        lanes = crop_lane_graph(load_vector_map(Path(maps[c["city"]])), hist[-1], ctx.map_radius_m, ctx.num_scales)
    res.scenarios.append(Scenario(
        scenario_id=path.stem, dt_s=dt, hist_xy_m=hist.copy(), fut_xy_m=fut, nbr_hist_xy_m=nbr_xy, nbr_valid=nbr_valid,
        lanes=lanes, lat_label=int(lat), headway_s=float(hw),
        diagnostics={"file": path.relative_to(ctx.root).as_posix(), "city": c["city"],
                     "target_track": c["track_ids"][agent], "nbr_track_ids": [c["track_ids"][k] for k in nbr],
                     "timestamps": [float(uniq_ts[0]), float(uniq_ts[need - 1])]}))
    return res


@register_dataset
class Argoverse1(FileDataset):
    """Argoverse 1 Motion Forecasting sequences (CSV), with the vector map when given."""

    name = "argoverse1"
    version = "3"  # 2: side-edge ties broken within rounding (shared lane-graph code); 3: keyed cap draw
    one_scenario_per_file = True
    dt_s = NOMINAL_DT_S
    t_hist = T_HIST
    t_fut = T_FUT
    splits = ("train", "val", "test_obs", "forecasting_sample")
    no_future_splits = ("test_obs",)
    default_splits = ("train", "val", "val")  # run roles train/val/test: test_obs has no future
    layout = ("<root>/{train,val,test_obs,forecasting_sample}/data/<sequence id>.csv, optional "
              "<root>/map_files/pruned_argoverse_{MIA_10316,PIT_10314}_vector_map.xml")

    def split_files(self, root: Path, split: str) -> list[Path]:
        return list_files(root / split / "data", "*.csv")

    def extra_fingerprint(self, root: Path) -> dict[str, Any]:
        return {"maps": fingerprint_files(map_files(root).values(), root)}

    def parse_function(self):
        return parse

    def init_function(self):
        return init_maps

    def make_context(self, root: Path, split: str, opts: DatasetOptions, *, lanes: bool) -> Context:
        maps = map_files(root)
        if lanes and not maps:
            msg = (f"argoverse1: no vector map under {root / 'map_files'} "
                   "(pruned_argoverse_*_vector_map.xml); building map-free scenarios (no lane graph)")
            warnings.warn(msg, UserWarning, stacklevel=4)
            log.warning(msg)
        return Context(root=root, has_future=split not in self.no_future_splits, lanes=lanes,
                       num_scales=int(opts.extra.get("num_scales", 6)),
                       map_radius_m=float(opts.extra.get("map_radius_m", DEFAULT_MAP_RADIUS_M)),
                       maps=tuple(sorted((k, str(v)) for k, v in maps.items())))

    def extra_report(self, root: Path, split: str, outcome: ParseOutcome) -> dict[str, Any]:
        maps = map_files(root)
        no_map = Counter(s.diagnostics.get("city", "") for s in outcome.scenarios if s.lanes is None)
        if maps and no_map:
            warnings.warn(f"argoverse1: no vector map for cities {sorted(no_map)} under {root / 'map_files'}; "
                          f"{sum(no_map.values())} scenarios of split {split!r} are map-free", UserWarning,
                          stacklevel=4)
        return {"map": {"files": sorted(p.name for p in maps.values()),
                        "scenarios_without_map_by_city": dict(sorted(no_map.items()))}}
