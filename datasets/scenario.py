"""The one scenario structure every dataset produces (docs/SCENARIO.md explains it at length).

A :class:`Scenario` is one target vehicle, its neighbours and, where the dataset has one, a lane
graph. Everything is in the dataset's own **world frame**, in metres and seconds, float64, exactly
as read from the files; the model normalises to the target's frame inside its differentiable
forward pass, so attacks perturb these world-frame positions.

Field names carry shape and unit: ``hist_xy_m: (T_hist, 2)`` means metres, T_hist rows.

Lane graph (LaneGCN's representation): one node per centreline *segment*, with its midpoint
``ctrs_m`` and its vector ``vecs_m`` (end - start). Relations are edge lists ``(2, E)`` of node
indices ``[u, v]`` meaning "v is related to u": ``pre[k]`` holds pairs where v is the predecessor
of u at ``2**k`` segments along the lane, ``suc[k]`` likewise for successors, ``left``/``right``
where v is u's neighbour on that side.

Caches never use pickle: :func:`pack_scenarios` flattens a list of scenarios into named numpy
arrays (saved with ``np.savez``, loaded with ``allow_pickle=False``) and :func:`unpack_scenarios`
restores it.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from trajrobust.datasets.ragged import ragged_arange

# Lateral intent classes (docs/METHOD.md §5). -1 means "no label".
LAT_FORWARD, LAT_LEFT, LAT_RIGHT, LAT_NONE = 0, 1, 2, -1
LAT_NAMES = {LAT_FORWARD: "forward", LAT_LEFT: "left", LAT_RIGHT: "right", LAT_NONE: "none"}


@dataclass
class LaneGraph:
    """Lane centreline segments and their relations (world frame, metres)."""

    ctrs_m: np.ndarray  # (L, 2) segment midpoints
    vecs_m: np.ndarray  # (L, 2) segment vectors, end - start
    turn: np.ndarray  # (L, 2) float, one-hot [left, right]; zeros = no turn
    control: np.ndarray  # (L,) float, 1 where the lane has traffic control
    intersect: np.ndarray  # (L,) float, 1 where the segment lies in an intersection
    pre: list[np.ndarray]  # per dilation k: (2, E) int64, v = predecessor of u at 2**k segments
    suc: list[np.ndarray]  # per dilation k: (2, E) int64, v = successor of u at 2**k segments
    left: np.ndarray  # (2, E) int64, v = left neighbour of u
    right: np.ndarray  # (2, E) int64, v = right neighbour of u

    @property
    def num_nodes(self) -> int:
        return int(self.ctrs_m.shape[0])

    @property
    def num_scales(self) -> int:
        return len(self.pre)

    def validate(self, where: str = "lane graph") -> None:
        """Raise ValueError naming ``where`` if shapes or indices are inconsistent."""
        n = self.num_nodes
        for name, arr, shape in (("ctrs_m", self.ctrs_m, (n, 2)), ("vecs_m", self.vecs_m, (n, 2)),
                                 ("turn", self.turn, (n, 2)), ("control", self.control, (n,)),
                                 ("intersect", self.intersect, (n,))):
            if arr.shape != shape:
                raise ValueError(f"{where}: {name} has shape {arr.shape}, expected {shape}")
        if len(self.pre) != len(self.suc):
            raise ValueError(f"{where}: {len(self.pre)} predecessor scales but {len(self.suc)} successor scales")
        for name, edges in [*(("pre%d" % k, e) for k, e in enumerate(self.pre)),
                            *(("suc%d" % k, e) for k, e in enumerate(self.suc)),
                            ("left", self.left), ("right", self.right)]:
            if edges.ndim != 2 or edges.shape[0] != 2:
                raise ValueError(f"{where}: edge list {name} has shape {edges.shape}, expected (2, E)")
            if edges.size and (edges.min() < 0 or edges.max() >= n):
                raise ValueError(f"{where}: edge list {name} names a node outside 0..{n - 1}")


@dataclass
class Scenario:
    """One prediction problem: a target vehicle, its neighbours and the map around it."""

    scenario_id: str
    dt_s: float  # time step of the history/future grid
    hist_xy_m: np.ndarray  # (T_hist, 2) target's observed positions, world frame
    fut_xy_m: np.ndarray  # (T_fut, 2) target's future positions; all NaN when the split has none
    nbr_hist_xy_m: np.ndarray  # (N, T_hist, 2) neighbours' observed positions (0 where invalid)
    nbr_valid: np.ndarray  # (N, T_hist) bool
    lanes: LaneGraph | None = None
    heading_rad: float = float("nan")  # target heading at the last observed frame, if the data has it
    lat_label: int = LAT_NONE  # 0 forward, 1 left, 2 right, -1 none (docs/METHOD.md §5)
    headway_s: float = float("nan")  # time headway label, NaN = none
    # Anything a dataset wants to keep for diagnostics (true manoeuvre, driver headway, city...).
    diagnostics: dict[str, Any] = field(default_factory=dict)

    @property
    def has_future(self) -> bool:
        return bool(np.isfinite(self.fut_xy_m).all())

    @property
    def t_hist(self) -> int:
        return int(self.hist_xy_m.shape[0])

    @property
    def t_fut(self) -> int:
        return int(self.fut_xy_m.shape[0])

    @property
    def frame_origin_m(self) -> np.ndarray:
        """Origin of the frame the model normalises to (benign): the last observed position."""
        return self.hist_xy_m[-1]

    @property
    def frame_heading_rad(self) -> float:
        """Heading of the benign normalisation frame (see :func:`frame_heading`)."""
        return frame_heading(self.hist_xy_m, self.heading_rad)

    def validate(self, where: str | None = None) -> None:
        where = where or f"scenario {self.scenario_id}"
        th = self.t_hist
        if self.hist_xy_m.shape != (th, 2):
            raise ValueError(f"{where}: hist_xy_m has shape {self.hist_xy_m.shape}, expected (T_hist, 2)")
        if not np.isfinite(self.hist_xy_m).all():
            raise ValueError(f"{where}: target history has NaN or inf")
        if self.fut_xy_m.ndim != 2 or self.fut_xy_m.shape[1] != 2:
            raise ValueError(f"{where}: fut_xy_m has shape {self.fut_xy_m.shape}, expected (T_fut, 2)")
        n = self.nbr_hist_xy_m.shape[0]
        if self.nbr_hist_xy_m.shape != (n, th, 2) or self.nbr_valid.shape != (n, th):
            raise ValueError(f"{where}: neighbour arrays {self.nbr_hist_xy_m.shape} / {self.nbr_valid.shape} "
                             f"do not match T_hist={th}")
        if self.lat_label not in LAT_NAMES:
            raise ValueError(f"{where}: lat_label {self.lat_label} not in {sorted(LAT_NAMES)}")
        if self.lanes is not None:
            self.lanes.validate(f"{where}: lane graph")


def cv_forecast(hist: np.ndarray, t_fut: int, dt: float, window_s: float = 0.5) -> np.ndarray:
    """Numpy twin of :func:`trajrobust.metrics.constant_velocity` for one (T_hist, 2) history."""
    k = int(min(max(round(window_s / dt), 1), len(hist) - 1))
    vel = (hist[-1] - hist[-1 - k]) / (k * dt)
    return hist[-1] + vel * (np.arange(1, t_fut + 1) * dt)[:, None]


def cv_ade_of(scenarios: list[Scenario]) -> float | None:
    """Mean ADE (m) of the constant-velocity forecast over the scenarios with a future (a split's
    difficulty, reported beside its counts); None when none has one."""
    errs = [float(np.linalg.norm(cv_forecast(s.hist_xy_m, s.t_fut, s.dt_s) - s.fut_xy_m, axis=-1).mean())
            for s in scenarios if s.t_fut and np.isfinite(s.fut_xy_m).all()]
    return float(np.mean(errs)) if errs else None


def frame_heading(hist_xy_m: np.ndarray, heading_rad: float = float("nan"), min_disp_m: float = 0.5) -> float:
    """Heading of the normalisation frame, the same rule the model applies differentiably.

    The displacement over the last (up to) 5 frames when it is longer than ``min_disp_m``;
    otherwise the dataset's own heading; otherwise the longest displacement in the history;
    otherwise 0.
    """
    span = hist_xy_m[-1] - hist_xy_m[max(0, len(hist_xy_m) - 5)]
    if np.hypot(*span) > min_disp_m:
        return float(np.arctan2(span[1], span[0]))
    if np.isfinite(heading_rad):
        return float(heading_rad)
    span = hist_xy_m[-1] - hist_xy_m[0]
    if np.hypot(*span) > 1e-3:
        return float(np.arctan2(span[1], span[0]))
    return 0.0


# ----------------------------------------------------------------------------------------------
# Pickle-free packing for caches.

def _concat(parts: list[np.ndarray], empty_shape: tuple[int, ...], dtype) -> np.ndarray:
    return np.concatenate(parts, axis=0).astype(dtype) if parts else np.zeros(empty_shape, dtype)


def pack_scenarios(scenarios: list[Scenario]) -> dict[str, np.ndarray]:
    """Flatten scenarios into named arrays (ragged parts via offsets). Inverse: unpack_scenarios."""
    if not scenarios:
        return {"n": np.array(0)}
    th = scenarios[0].t_hist
    num_scales = max((s.lanes.num_scales for s in scenarios if s.lanes is not None), default=0)
    out: dict[str, Any] = {
        "n": np.array(len(scenarios)),
        "scenario_id": np.array([s.scenario_id for s in scenarios], dtype=np.str_),
        "dt_s": np.array([s.dt_s for s in scenarios], np.float64),
        "hist_xy_m": np.stack([s.hist_xy_m for s in scenarios]).astype(np.float64),
        "fut_xy_m": np.stack([s.fut_xy_m for s in scenarios]).astype(np.float64),
        "heading_rad": np.array([s.heading_rad for s in scenarios], np.float64),
        "lat_label": np.array([s.lat_label for s in scenarios], np.int64),
        "headway_s": np.array([s.headway_s for s in scenarios], np.float64),
        "diagnostics_json": np.array([json.dumps(s.diagnostics, sort_keys=True) for s in scenarios], dtype=np.str_),
        "nbr_count": np.array([s.nbr_hist_xy_m.shape[0] for s in scenarios], np.int64),
        "nbr_hist_xy_m": _concat([s.nbr_hist_xy_m for s in scenarios], (0, th, 2), np.float64),
        "nbr_valid": _concat([s.nbr_valid for s in scenarios], (0, th), bool),
        "has_lanes": np.array([s.lanes is not None for s in scenarios]),
        "lane_count": np.array([s.lanes.num_nodes if s.lanes is not None else 0 for s in scenarios], np.int64),
        "num_scales": np.array(num_scales),
    }
    lanes = [s.lanes for s in scenarios if s.lanes is not None]
    for name, width in (("ctrs_m", (2,)), ("vecs_m", (2,)), ("turn", (2,)), ("control", ()), ("intersect", ())):
        out["lane_" + name] = _concat([getattr(g, name) for g in lanes], (0, *width), np.float64)
    rels = [f"pre{k}" for k in range(num_scales)] + [f"suc{k}" for k in range(num_scales)] + ["left", "right"]
    # node indices are per graph: uint16 on disk where every graph fits (a quarter of int64; the
    # dilated edges are most of a cache's bytes), else int32; unpack restores int64
    small = max((g.num_nodes for g in lanes), default=0) <= np.iinfo(np.uint16).max + 1
    index_type = np.uint16 if small else np.int32
    for rel in rels:
        edges = [_edges_of(g, rel) for g in lanes]
        out[f"edge_{rel}_count"] = np.array([e.shape[1] for e in edges], np.int64)
        out[f"edge_{rel}"] = (np.concatenate(edges, axis=1).astype(index_type) if edges
                              else np.zeros((2, 0), index_type))
    return out


def _edges_of(g: LaneGraph, rel: str) -> np.ndarray:
    if rel.startswith("pre"):
        return g.pre[int(rel[3:])]
    if rel.startswith("suc"):
        return g.suc[int(rel[3:])]
    return getattr(g, rel)


def unpack_scenarios(arrays: dict[str, np.ndarray] | Any) -> list[Scenario]:
    """Rebuild the scenario list written by :func:`pack_scenarios`."""
    n = int(arrays["n"])
    if n == 0:
        return []
    num_scales = int(arrays["num_scales"])
    rels = [f"pre{k}" for k in range(num_scales)] + [f"suc{k}" for k in range(num_scales)] + ["left", "right"]
    nbr_off = np.concatenate([[0], np.cumsum(arrays["nbr_count"])])
    lane_off = np.concatenate([[0], np.cumsum(arrays["lane_count"])])
    edge_off = {rel: np.concatenate([[0], np.cumsum(arrays[f"edge_{rel}_count"])]) for rel in rels}
    lane_arrays = {k: arrays["lane_" + k] for k in ("ctrs_m", "vecs_m", "turn", "control", "intersect")}
    edge_arrays = {rel: arrays[f"edge_{rel}"].astype(np.int64) for rel in rels}
    has_lanes = arrays["has_lanes"]
    out, g_idx = [], 0
    for i in range(n):
        lanes = None
        if has_lanes[i]:
            a, b = lane_off[i], lane_off[i + 1]
            e = {rel: edge_arrays[rel][:, edge_off[rel][g_idx]:edge_off[rel][g_idx + 1]] for rel in rels}
            lanes = LaneGraph(
                ctrs_m=lane_arrays["ctrs_m"][a:b], vecs_m=lane_arrays["vecs_m"][a:b],
                turn=lane_arrays["turn"][a:b], control=lane_arrays["control"][a:b],
                intersect=lane_arrays["intersect"][a:b],
                pre=[e[f"pre{k}"] for k in range(num_scales)], suc=[e[f"suc{k}"] for k in range(num_scales)],
                left=e["left"], right=e["right"])
            g_idx += 1
        a, b = nbr_off[i], nbr_off[i + 1]
        out.append(Scenario(
            scenario_id=str(arrays["scenario_id"][i]), dt_s=float(arrays["dt_s"][i]),
            hist_xy_m=arrays["hist_xy_m"][i], fut_xy_m=arrays["fut_xy_m"][i],
            nbr_hist_xy_m=arrays["nbr_hist_xy_m"][a:b], nbr_valid=arrays["nbr_valid"][a:b], lanes=lanes,
            heading_rad=float(arrays["heading_rad"][i]), lat_label=int(arrays["lat_label"][i]),
            headway_s=float(arrays["headway_s"][i]), diagnostics=json.loads(str(arrays["diagnostics_json"][i]))))
    return out


def dilate_edges(edges0: np.ndarray, num_nodes: int, num_scales: int) -> list[np.ndarray]:
    """LaneGCN's multi-scale relations: edge lists of A, A^2, A^4, ... for the one-step relation A.

    ``edges0`` is (2, E) with [u, v] = "v follows u by one segment"; entry k of the result is the
    boolean matrix power A^(2**k) as a (2, E_k) edge list (branches included), sorted by (u, v)
    without repeats.
    """
    edges0 = np.asarray(edges0, np.int64).reshape(2, -1)
    n = max(int(num_nodes), 1)
    bits = (n - 1).bit_length()  # an edge is one int64 key u << bits | v: sorting keys sorts by (u, v)
    key = _sorted_unique(edges0[0] << bits | edges0[1])
    out = []
    for k in range(num_scales):
        if k > 0:
            key = _square(key, n, bits)
        out.append(np.stack([key >> bits, key & ((1 << bits) - 1)]))
    return out


def _square(key: np.ndarray, n: int, bits: int) -> np.ndarray:
    """Sorted unique keys of the two-edge paths u -> v -> w over the sorted unique edge ``key``s:
    the boolean square of a sparse matrix as one edge join (no sparse library needed)."""
    src, dst = key >> bits, key & ((1 << bits) - 1)
    indptr = np.zeros(n + 1, np.int64)  # src is sorted: node v's edges are indptr[v]:indptr[v+1]
    np.cumsum(np.bincount(src, minlength=n), out=indptr[1:])
    start, cnt = indptr[dst], indptr[dst + 1] - indptr[dst]
    if (cnt == 1).all():  # LaneGCN graphs are mostly chains: each path continues one way
        return _sorted_unique(src << bits | dst[start])
    idx = ragged_arange(start, cnt)  # edge index of each path's second step
    return _sorted_unique(np.repeat(src, cnt) << bits | dst[idx])


def _sorted_unique(a: np.ndarray) -> np.ndarray:
    a = np.sort(a, kind="stable")  # timsort: the keys come in sorted runs; sort + mask beats np.unique
    return a[np.concatenate([[True], a[1:] != a[:-1]])] if a.size else a
