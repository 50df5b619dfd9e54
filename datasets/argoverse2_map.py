"""Argoverse 2 static maps (``log_map_archive_*.json`` beside each scenario, docs/DATASETS.md), decoded
with typed msgspec structs into a LaneGCN lane graph.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

import msgspec
import numpy as np

from trajrobust.datasets.lanegraph import build_lane_graph_flat, links_to_pairs, midlines, turns_flat
from trajrobust.datasets.ragged import offsets, ragged_arange
from trajrobust.datasets.raw import DatasetFormatError
from trajrobust.datasets.scenario import LaneGraph

TURN_ANGLE_RAD = np.radians(45.0)  # a lane turns when its heading changes by more than this


# gc=False: decoded JSON holds no reference cycles, and untracked structs allocate and free faster
class _Point(msgspec.Struct, gc=False):  # z is not used
    x: float
    y: float


class _LaneSegment(msgspec.Struct, gc=False):  # docs/DATASETS.md; keys the adapter does not use are ignored
    id: int
    is_intersection: bool
    # the boundaries stay raw JSON (checked for syntax only) until a lane without a centreline
    # needs them: building their points would be most of the decoding time
    left_lane_boundary: msgspec.Raw
    right_lane_boundary: msgspec.Raw
    left_neighbor_id: int | None
    right_neighbor_id: int | None
    predecessors: list[int]
    successors: list[int]
    centerline: list[_Point] | None = None


class _MapArchive(msgspec.Struct):
    lane_segments: dict[str, _LaneSegment]


# typed decoding checks the schema while it parses and builds no dict per point: about half the
# time of a generic JSON parser plus a walk over its output
_MAP_DECODER = msgspec.json.Decoder(_MapArchive)
_SEGMENT_DECODER = msgspec.json.Decoder(_LaneSegment)
_POINTS_DECODER = msgspec.json.Decoder(list[_Point])


def _decode_map(map_path: Path) -> list[_LaneSegment]:
    try:
        raw = map_path.read_bytes()
    except FileNotFoundError:
        raise DatasetFormatError(map_path, None, "map file is missing", kind="missing file") from None
    try:
        return list(_MAP_DECODER.decode(raw).lane_segments.values())
    except msgspec.ValidationError as exc:
        raise _schema_error(map_path, raw, exc) from None
    except msgspec.DecodeError as exc:
        m = re.search(r"\(byte (\d+)\)", str(exc))
        line = raw[:int(m.group(1))].count(b"\n") + 1 if m else None
        raise DatasetFormatError(map_path, line, f"not valid JSON ({exc})", kind="unparsable") from None


def _schema_error(map_path: Path, raw: bytes, exc: Exception) -> DatasetFormatError:
    """The error for a map that is JSON but not the lane-segment schema, naming the lane segment
    (the typed decoder's path does not carry dict keys, so the segments are checked one by one)."""
    def error(where: str, msg: str) -> DatasetFormatError:
        kind = "missing key" if msg.startswith("Object missing required field") else "bad map"
        return DatasetFormatError(map_path, None, f"{where}: {msg}", kind=kind)

    try:
        data = msgspec.json.decode(raw)
    except msgspec.DecodeError:  # valid for the typed decoder up to the schema error, invalid later
        return error("map archive", str(exc))
    segs = data.get("lane_segments") if isinstance(data, dict) else None
    if not isinstance(segs, dict):
        return DatasetFormatError(map_path, None, "no 'lane_segments' object at the top level", kind="missing key")
    for key, seg in segs.items():
        try:
            _SEGMENT_DECODER.decode(msgspec.json.encode(seg))
        except msgspec.ValidationError as e:
            lane = seg.get("id", key) if isinstance(seg, dict) else key
            return error(f"lane segment {lane}", str(e))
    return error("map archive", str(exc))


def _points(pts: list[_Point], map_path: Path, lane: int, key: str) -> np.ndarray:
    """One lane's polyline, or the error naming the lane and key."""
    arr = np.array([(p.x, p.y) for p in pts], np.float64).reshape(-1, 2)
    if len(arr) < 2:
        raise DatasetFormatError(map_path, None, f"lane segment {lane}: {key} has {len(arr)} point(s), need 2",
                                 kind="bad map")
    if not np.isfinite(arr).all():
        raise DatasetFormatError(map_path, None, f"lane segment {lane}: {key} has NaN or inf", kind="NaN or inf")
    return arr


def _boundary(seg: _LaneSegment, key: str, map_path: Path) -> list[_Point]:
    try:
        return _POINTS_DECODER.decode(getattr(seg, key))
    except msgspec.DecodeError as exc:  # ValidationError included
        raise DatasetFormatError(map_path, None, f"lane segment {seg.id}: {key}: {exc}", kind="bad map") from None


def _polylines(segs: list[_LaneSegment], map_path: Path) -> tuple[np.ndarray, np.ndarray, list[int]]:
    """Concatenated (M, 2) points of each lane's ``centerline``, or of its two boundaries where it
    has none (in that order), the count per polyline, and which polylines start a boundary pair."""
    lists, pairs = [], []
    for seg in segs:
        if seg.centerline:
            lists.append(seg.centerline)
        else:
            pairs.append(len(lists))
            lists += [_boundary(seg, "left_lane_boundary", map_path), _boundary(seg, "right_lane_boundary", map_path)]
    counts = np.array([len(pts) for pts in lists], np.int64)
    flat = np.array([v for pts in lists for p in pts for v in (p.x, p.y)], np.float64).reshape(-1, 2)
    if (counts < 2).any() or not np.isfinite(flat).all():  # rare: find and name the culprit
        i = 0
        for seg in segs:
            keys = ("centerline",) if seg.centerline else ("left_lane_boundary", "right_lane_boundary")
            for key in keys:
                _points(lists[i], map_path, seg.id, key)
                i += 1
    return flat, counts, pairs


def _with_midlines(flat: np.ndarray, counts: np.ndarray, pairs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Polylines ``flat``/``counts`` with each boundary pair (polylines ``p`` and ``p + 1`` for p in
    ``pairs``) replaced by its midline: one polyline per lane, in lane order."""
    start = offsets(counts)
    both = np.stack([pairs, pairs + 1], axis=1).ravel()  # each lane's left boundary, then its right
    mid, mid_counts = midlines(flat[ragged_arange(start[both], counts[both])], counts[both])
    # each lane's points come from ``flat`` (its centreline) or from ``mid``: gather from both stacked
    lane_poly = np.delete(np.arange(len(counts)), pairs + 1)  # a lane's (first) polyline
    is_mid = np.isin(lane_poly, pairs)
    lane_start, lane_count = start[lane_poly], counts[lane_poly]
    lane_start[is_mid] = len(flat) + offsets(mid_counts)
    lane_count[is_mid] = mid_counts
    return np.concatenate([flat, mid])[ragged_arange(lane_start, lane_count)], lane_count


def read_map(map_path: Path, num_scales: int) -> tuple[LaneGraph, dict[str, Any]]:
    """Lane graph of a scenario's ``log_map_archive_*.json`` (see module docstring)."""
    segs = _decode_map(map_path)
    if not segs:  # the scenario would count as "with map" but have no lanes to attack or predict on
        raise DatasetFormatError(map_path, None, "the map has no lane segments ('lane_segments' is empty)",
                                 kind="bad map")
    flat, counts, pairs = _polylines(segs, map_path)
    if pairs:  # some lanes have only boundaries: replace each boundary pair by its midline
        flat, counts = _with_midlines(flat, counts, np.array(pairs, np.int64))
    try:
        lane_ids = np.array([s.id for s in segs], np.int64)
        lane_idx = np.arange(len(segs))
        pre_src = np.repeat(lane_idx, [len(s.predecessors) for s in segs])
        pre_dst = np.array([x for s in segs for x in s.predecessors], np.int64)
        suc_src = np.repeat(lane_idx, [len(s.successors) for s in segs])
        suc_dst = np.array([x for s in segs for x in s.successors], np.int64)
        left = np.array([(i, s.left_neighbor_id) for i, s in enumerate(segs) if s.left_neighbor_id is not None],
                        np.int64).reshape(-1, 2)
        right = np.array([(i, s.right_neighbor_id) for i, s in enumerate(segs) if s.right_neighbor_id is not None],
                         np.int64).reshape(-1, 2)
    except OverflowError as exc:
        raise DatasetFormatError(map_path, None, f"a lane id or link does not fit in 64 bits ({exc})",
                                 kind="bad map") from None
    graph = build_lane_graph_flat(
        flat, counts, pre_pairs=links_to_pairs(lane_ids, pre_src, pre_dst),
        suc_pairs=links_to_pairs(lane_ids, suc_src, suc_dst),
        left_pairs=links_to_pairs(lane_ids, left[:, 0], left[:, 1]),
        right_pairs=links_to_pairs(lane_ids, right[:, 0], right[:, 1]),
        turn=turns_flat(flat, counts, TURN_ANGLE_RAD), control=np.zeros(len(segs)),
        intersect=np.array([s.is_intersection for s in segs], np.float64),
        num_scales=num_scales)
    return graph, {"lanes": len(segs), "lanes_with_centerline": len(segs) - len(pairs)}


def map_path_of(parquet: Path) -> Path:
    sid = parquet.stem[len("scenario_"):]
    return parquet.parent / f"log_map_archive_{sid}.json"
