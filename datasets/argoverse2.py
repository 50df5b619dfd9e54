"""Argoverse 2 Motion Forecasting adapter (Wilson et al., NeurIPS Datasets 2021; docs/DATASETS.md).

Layout: ``<root>/<split>/<scenario_id>/scenario_<scenario_id>.parquet`` and
``log_map_archive_<scenario_id>.json`` beside it, splits ``train``, ``val``, ``test``.

Protocol (docs/METHOD.md §1): 110 steps at 10 Hz, 50 observed + 60 future; we take the last 20
observed (timesteps 30-49) as history and the first 30 future (50-79) as future **(ours)**. The
target is ``focal_track_id``; its heading at timestep 49 is the scenario's ``heading_rad``.
Neighbours: every other track of a dynamic type (vehicle, pedestrian, motorcyclist, cyclist, bus)
observed at timestep 49 (LaneGCN keeps actors present at the last observed frame), with validity
masks over 30-49. ``test`` holds timesteps 0-49 only: its futures are NaN and it has no labels.

Lane graph: all lane segments of the scenario's local map; the centreline is ``centerline`` where
present, else the midline of the two lane boundaries (both resampled to the larger point count).
Links to lanes absent from the local map are dropped. AV2 has no turn tag, so the turn attribute
is derived from the centreline: a total heading change above 45 degrees left (right) is a left
(right) turn **(ours)**; ``intersect`` from ``is_intersection``; ``control`` is 0 (AV2 has no
traffic-control attribute). Dilation scales: ``opts.extra["num_scales"]`` (default 6).

Physical limits: focal and scored tracks (object_category >= 2) of type vehicle or bus, each run of
consecutive timesteps a track, at 0.1 s **(ours: fragments are left out as too noisy)**.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from trajrobust.datasets.adapter import FileDataset
from trajrobust.datasets.argoverse2_map import map_path_of, read_map
from trajrobust.datasets.base import DatasetOptions, register_dataset
from trajrobust.datasets.checks import finite_or_error, first_duplicate, plausible_or_error
from trajrobust.datasets.labels import headway_label, lateral_label
from trajrobust.datasets.raw import DatasetFormatError, FileResult
from trajrobust.datasets.scenario import Scenario

DT_S = 0.1
HIST_STEPS = range(30, 50)  # last 20 of the 50 observed timesteps
FUT_STEPS = range(50, 80)  # first 30 of the 60 future timesteps
LAST_OBS = 49
NUM_TIMESTAMPS = 110
MAX_TIMESTAMPS = 10_000  # 1000 s at 10 Hz: beyond it the value is corrupt, not a long scenario
DYNAMIC_TYPES = ("vehicle", "pedestrian", "motorcyclist", "cyclist", "bus")  # av2's dynamic object types
VEHICLE_TYPES = ("vehicle", "bus")
SCORED_CATEGORIES = (2, 3)  # SCORED_TRACK, FOCAL_TRACK

# column -> kind of Arrow type it must have (docs/DATASETS.md, "Argoverse 2 Motion Forecasting")
COLUMNS = {
    "observed": "bool", "track_id": "string", "object_type": "string", "object_category": "integer",
    "timestep": "integer", "position_x": "floating", "position_y": "floating", "heading": "floating",
    "velocity_x": "floating", "velocity_y": "floating", "scenario_id": "string", "focal_track_id": "string",
    "city": "string", "start_timestamp": "number", "end_timestamp": "number", "num_timestamps": "integer",
}
FLOAT_COLUMNS = ("position_x", "position_y", "heading", "velocity_x", "velocity_y")


@dataclass(frozen=True)
class Context:
    root: Path
    has_future: bool
    lanes: bool  # False: only the limit tracks and usability are needed (limits pass)
    num_scales: int


def _type_ok(kind: str, typ) -> bool:
    import pyarrow.types as pt

    if pt.is_dictionary(typ):
        typ = typ.value_type
    if kind == "string":
        return pt.is_string(typ) or pt.is_large_string(typ) or pt.is_string_view(typ)
    if kind == "bool":
        return pt.is_boolean(typ)
    if kind == "integer":
        return pt.is_integer(typ)
    if kind == "floating":
        return pt.is_floating(typ)
    if kind == "number":  # start/end_timestamp: int64 or float64
        return pt.is_integer(typ) or pt.is_floating(typ)
    raise AssertionError(kind)


def _codes(col) -> tuple[np.ndarray, list[str]]:
    """Integer codes and the distinct values of a string column, numbered by first appearance."""
    import pyarrow as pa
    import pyarrow.compute as pc

    if isinstance(col, pa.ChunkedArray):  # row groups carry their own dictionaries: unify them first
        col = (col.unify_dictionaries() if pa.types.is_dictionary(col.type) else col).combine_chunks()
    if not pa.types.is_dictionary(col.type):
        col = pc.dictionary_encode(col)  # numbers values by first appearance already
    idx = col.indices.to_numpy(zero_copy_only=False).astype(np.int64)
    values = col.dictionary.to_pylist()
    # a file's dictionary may list values in any order (or twice): renumber by first appearance
    order = np.argsort(idx, kind="stable")
    starts = np.concatenate([[True], idx[order][1:] != idx[order][:-1]]) if idx.size else np.zeros(0, bool)
    codes_seen = idx[np.sort(order[starts])]  # the distinct codes, in order of first appearance
    new_code: dict[str, int] = {}
    remap = np.zeros(len(values), np.int64)
    for c in codes_seen.tolist():
        remap[c] = new_code.setdefault(values[c], len(new_code))
    return remap[idx], list(new_code)


STRING_COLUMNS = tuple(c for c, kind in COLUMNS.items() if kind == "string")


def _read_table(path: Path):
    """The parquet's table after checking its schema (columns present, types); string columns come
    as dictionaries (parquet stores them so: no string per row is built)."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    try:  # ParquetFile on the bytes, single-threaded: half the cost of pq.read_table on small files
        source = pa.BufferReader(path.read_bytes())
        try:
            pf = pq.ParquetFile(source, pre_buffer=False, read_dictionary=STRING_COLUMNS)
        except KeyError:  # a string column is missing: open plainly, the schema check names it
            source.seek(0)
            pf = pq.ParquetFile(source, pre_buffer=False)
    except Exception as exc:  # arrow raises several types for unreadable files
        raise DatasetFormatError(path, None, f"not a readable parquet file ({exc})", kind="unreadable") from None
    schema = pf.schema_arrow
    for col, kind in COLUMNS.items():
        if col not in schema.names:
            raise DatasetFormatError(path, None, f"missing column {col!r}", kind="missing column")
        typ = schema.field(col).type
        if not _type_ok(kind, typ):
            raise DatasetFormatError(path, None, f"column {col!r} has type {typ}, expected {kind}",
                                     kind="wrong type")
    try:
        return pf.read(use_threads=False)
    except Exception as exc:
        raise DatasetFormatError(path, None, f"not a readable parquet file ({exc})", kind="unreadable") from None


def read_tracks(path: Path) -> dict[str, Any]:
    """Read and check one scenario parquet; returns dense per-track grids (NaN where absent)."""
    table = _read_table(path)
    for col in COLUMNS:
        if table.column(col).null_count:
            import pyarrow.compute as pc

            i = int(np.argmax(pc.is_null(table.column(col)).to_numpy(zero_copy_only=False)))
            raise DatasetFormatError(path, i + 1, f"column {col!r} has a missing value", kind="missing value",
                                     row_kind="row")
    row = lambda i: i + 1  # noqa: E731  (1-based table rows)
    floats = {name: table.column(name).to_numpy().astype(np.float64) for name in FLOAT_COLUMNS}
    for name, values in floats.items():
        finite_or_error(values, path, name, row, row_kind="row")
    xy = np.stack([floats["position_x"], floats["position_y"]], axis=1)
    step = table.column("timestep").to_numpy().astype(np.int64)
    n_ts = int(table.column("num_timestamps")[0].as_py()) if table.num_rows else NUM_TIMESTAMPS
    if not 0 < n_ts <= MAX_TIMESTAMPS:  # it sizes dense (tracks x timestamps) arrays
        raise DatasetFormatError(path, 1, f"num_timestamps {n_ts} is implausible (a scenario has {NUM_TIMESTAMPS}; "
                                 f"1..{MAX_TIMESTAMPS} accepted)", kind="bad value", row_kind="row")
    bad = (step < 0) | (step >= max(n_ts, LAST_OBS + 1))
    if bad.any():
        i = int(np.argmax(bad))
        raise DatasetFormatError(path, i + 1, f"timestep {step[i]} outside 0..{n_ts - 1}", kind="bad value",
                                 row_kind="row")
    track, track_ids = _codes(table.column("track_id"))
    plausible_or_error(xy, track, step * DT_S, path, row, row_kind="row")
    _, focal_ids = _codes(table.column("focal_track_id"))
    if len(focal_ids) != 1:
        raise DatasetFormatError(path, None, f"focal_track_id has {len(focal_ids)} values, expected one per file",
                                 kind="bad value")
    n_tr, n_t = len(track_ids), int(max(n_ts, step.max(initial=LAST_OBS) + 1))
    dup = first_duplicate(track * n_t + step)
    if dup is not None:
        raise DatasetFormatError(path, dup[1] + 1, f"duplicate (timestep {step[dup[1]]}, track "
                                 f"{track_ids[track[dup[1]]]!r}), first at row {dup[0] + 1}", kind="duplicate",
                                 row_kind="row")
    if focal_ids[0] not in track_ids:
        raise DatasetFormatError(path, None, f"no target: focal track {focal_ids[0]!r} has no rows", kind="no target")
    pos = np.full((n_tr, n_t, 2), np.nan)
    pos[track, step] = xy
    heading = np.full((n_tr, n_t), np.nan)
    heading[track, step] = floats["heading"]
    # per-track type and category from each track's first row
    first_row = np.unique(track, return_index=True)[1] if n_tr else np.zeros(0, np.int64)
    otype_codes, otype_names = _codes(table.column("object_type"))
    category = table.column("object_category").to_numpy().astype(np.int64)
    track_type = otype_codes[first_row]
    return {"pos": pos, "heading": heading, "track_ids": track_ids, "focal": track_ids.index(focal_ids[0]),
            "type": np.array(otype_names, dtype=object)[track_type] if n_tr else np.array([], object),
            "vehicle": np.array([n in VEHICLE_TYPES for n in otype_names], bool)[track_type],
            "dynamic": np.array([n in DYNAMIC_TYPES for n in otype_names], bool)[track_type],
            "category": category[first_row], "scenario_id": str(table.column("scenario_id")[0].as_py()),
            "city": str(table.column("city")[0].as_py())}


def _limit_tracks(t: dict[str, Any]) -> tuple[list[np.ndarray], list[float]]:
    """Runs of consecutive valid timesteps of scored/focal vehicle tracks (physical limits)."""
    keep = np.nonzero(t["vehicle"] & np.isin(t["category"], SCORED_CATEGORIES))[0]
    valid = np.isfinite(t["pos"][keep, :, 0]).astype(np.int8)
    edges = np.diff(np.pad(valid, ((0, 0), (1, 1))), axis=1)
    row, start = np.nonzero(edges == 1)  # row-major: each run's start and end pair up in order
    _, end = np.nonzero(edges == -1)
    long = end - start >= 4
    tracks = [t["pos"][keep[r], a:b].copy() for r, a, b in zip(row[long], start[long], end[long])]
    return tracks, [DT_S] * len(tracks)


def parse(path: Path, ctx: Context) -> FileResult:
    """One scenario parquet (and its map) -> at most one Scenario; see the module docstring."""
    res = FileResult(unusable=Counter())
    t = read_tracks(path)
    res.tracks, res.dts = _limit_tracks(t)
    pos, focal = t["pos"], t["focal"]
    hist = pos[focal, HIST_STEPS.start:HIST_STEPS.stop]
    if not t["vehicle"][focal]:
        res.unusable[f"target not a vehicle ({t['type'][focal]})"] += 1
        return res
    if not np.isfinite(hist).all():
        res.unusable["target not observed at every timestep 30-49"] += 1
        return res
    if ctx.has_future:
        if pos.shape[1] <= FUT_STEPS.stop - 1 or not np.isfinite(pos[focal, FUT_STEPS.start:FUT_STEPS.stop]).all():
            res.unusable["target has no complete future (timesteps 50-79)"] += 1
            return res
        fut = pos[focal, FUT_STEPS.start:FUT_STEPS.stop].copy()
    else:
        fut = np.full((len(FUT_STEPS), 2), np.nan)
    others = np.arange(pos.shape[0]) != focal
    nbr = np.nonzero(others & np.isfinite(pos[:, LAST_OBS, 0]) & t["dynamic"])[0]
    nbr_xy = pos[nbr, HIST_STEPS.start:HIST_STEPS.stop]
    nbr_valid = np.isfinite(nbr_xy[..., 0])
    nbr_xy = np.where(nbr_valid[..., None], nbr_xy, 0.0)
    heading = float(t["heading"][focal, LAST_OBS])
    lat, hw = -1, float("nan")
    if ctx.has_future:
        is_vehicle = t["vehicle"][nbr]
        lat = lateral_label(hist, fut, heading)
        hw = headway_label(hist, DT_S, nbr_xy[:, -1], nbr_valid[:, -1] & is_vehicle, heading)
    lanes, map_info = None, {}
    if ctx.lanes:
        lanes, map_info = read_map(map_path_of(path), ctx.num_scales)
    res.scenarios.append(Scenario(
        scenario_id=t["scenario_id"], dt_s=DT_S, hist_xy_m=hist.copy(), fut_xy_m=fut, nbr_hist_xy_m=nbr_xy,
        nbr_valid=nbr_valid, lanes=lanes, heading_rad=heading, lat_label=int(lat), headway_s=float(hw),
        diagnostics={"file": path.relative_to(ctx.root).as_posix(), "city": t["city"],
                     "target_track": t["track_ids"][focal], "nbr_track_ids": [t["track_ids"][k] for k in nbr],
                     **map_info}))
    return res


@register_dataset
class Argoverse2(FileDataset):
    """Argoverse 2 Motion Forecasting scenarios (parquet tracks + per-scenario map JSON)."""

    name = "argoverse2"
    version = "3"  # 2: side-edge ties broken within rounding, vectorised midlines; 3: keyed cap draw
    one_scenario_per_file = True
    dt_s = DT_S
    t_hist = len(HIST_STEPS)
    t_fut = len(FUT_STEPS)
    splits = ("train", "val", "test")
    no_future_splits = ("test",)
    default_splits = ("train", "val", "val")  # run roles train/val/test: test has no future
    layout = ("<root>/{train,val,test}/<scenario_id>/scenario_<scenario_id>.parquet and "
              "log_map_archive_<scenario_id>.json beside it")

    def split_files(self, root: Path, split: str) -> list[Path]:
        folder = root / split
        if not folder.is_dir():
            return []
        # a scenario folder without its parquet is reported by parse (missing file), not hidden
        return sorted(d / f"scenario_{d.name}.parquet" for d in folder.iterdir() if d.is_dir())

    def fingerprint(self, split: str, opts: DatasetOptions) -> dict[str, Any]:
        from trajrobust.datasets.fingerprint import fingerprint_files

        fp = super().fingerprint(split, opts)
        root = self.root_of(opts)  # the map archives are raw input too
        fp["maps"] = fingerprint_files([m for f in self.split_files(root, split)
                                        if (m := map_path_of(f)).exists()], root)
        return fp

    def parse_function(self):
        return parse_checked

    def make_context(self, root: Path, split: str, opts: DatasetOptions, *, lanes: bool) -> Context:
        return Context(root=root, has_future=split not in self.no_future_splits, lanes=lanes,
                       num_scales=int(opts.extra.get("num_scales", 6)))


def parse_checked(path: Path, ctx: Context) -> FileResult:
    """:func:`parse`, with a missing parquet reported as a malformed scenario folder."""
    if not path.exists():
        raise DatasetFormatError(path, None, "scenario folder has no scenario parquet", kind="missing file")
    return parse(path, ctx)
