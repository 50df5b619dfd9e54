"""LaneGCN-style lane graph of a synthetic road map (Liang et al., ECCV 2020, "Learning Lane Graph
Representations for Motion Forecasting").

Every lane centreline is cut into segments of about ``segment_m`` metres (LaneGCN's Argoverse
nodes are 10-point lane pieces of ~2 m steps); a node is a segment with its midpoint and vector.
Successor edges run along a lane and from a lane's last segment to the segment of each successor
lane where it enters (mid-lane for a merging taper); predecessor edges are their reverse; both are
dilated to 2**k segments with :func:`~trajrobust.datasets.scenario.dilate_edges` after cropping.
Left/right edges link a node to the node of the neighbour lane abreast of it (the same position on
the road's shared reference grid), built from both lanes and mirrored, so left and right are exact
reverses of each other. (``trajrobust.datasets.lanegraph`` serves the real datasets, whose lanes
are lane-level pieces with no shared grid; the synthetic map needs mid-lane merges and the grid.)
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from trajrobust.datasets.scenario import LaneGraph, dilate_edges
from trajrobust.datasets.synthetic.roads import TURN_LEFT, TURN_RIGHT, Lane, RoadMap


@dataclass
class MapGraph:
    """Segment graph of a whole map, before cropping to a scenario's radius."""

    ctrs: np.ndarray  # (N, 2)
    vecs: np.ndarray  # (N, 2)
    turn: np.ndarray  # (N, 2)
    control: np.ndarray  # (N,)
    intersect: np.ndarray  # (N,)
    lane_of: np.ndarray  # (N,) lane id of each node
    suc: np.ndarray  # (2, E) one segment along the lane graph
    left: np.ndarray  # (2, E) v is the left neighbour of u


def _segments(lane: Lane, segment_m: float) -> np.ndarray:
    cum, pts = lane.arc, lane.pts
    n = max(1, int(round(cum[-1] / segment_m)))
    at = np.linspace(0.0, cum[-1], n + 1)
    return np.stack([np.interp(at, cum, pts[:, 0]), np.interp(at, cum, pts[:, 1])], axis=1)


def _unique_edges(u: list[np.ndarray], v: list[np.ndarray]) -> np.ndarray:
    if not u:
        return np.zeros((2, 0), np.int64)
    key = np.unique(np.concatenate(u).astype(np.int64) << 32 | np.concatenate(v).astype(np.int64))
    return np.stack([key >> 32, key & 0xFFFFFFFF]).astype(np.int64)


def map_graph(road: RoadMap, segment_m: float = 2.5, centre: np.ndarray | None = None,
              radius_m: float = np.inf) -> MapGraph:
    """Segment graph of the lanes of ``road`` that come within ``radius_m`` of ``centre`` (all by default)."""
    lanes = road.lanes
    if centre is None:
        use = np.ones(len(lanes), bool)
    else:
        use = np.array([np.min(np.hypot(*(ln.pts - centre).T)) <= radius_m + segment_m for ln in lanes])
    first = np.zeros(len(lanes) + 1, np.int64)
    seg_pts: dict[int, np.ndarray] = {}
    for i, lane in enumerate(lanes):
        if use[i]:
            seg_pts[i] = _segments(lane, segment_m)
        first[i + 1] = first[i] + (len(seg_pts[i]) - 1 if use[i] else 0)
    count = int(first[-1])
    ids = [i for i in range(len(lanes)) if use[i]]
    ctrs = np.concatenate([(seg_pts[i][1:] + seg_pts[i][:-1]) / 2 for i in ids])
    vecs = np.concatenate([seg_pts[i][1:] - seg_pts[i][:-1] for i in ids])
    lane_of = np.repeat(np.arange(len(lanes)), np.diff(first))
    turn = np.zeros((count, 2))
    control = np.zeros(count)
    intersect = np.zeros(count)
    suc_u, suc_v, left_u, left_v = [], [], [], []
    for i in ids:
        lane = lanes[i]
        a, b = first[i], first[i + 1]
        turn[a:b, 0] = lane.turn == TURN_LEFT
        turn[a:b, 1] = lane.turn == TURN_RIGHT
        control[a:b] = float(lane.control)
        intersect[a:b] = float(lane.intersect)
        suc_u.append(np.arange(a, b - 1))
        suc_v.append(np.arange(a + 1, b))
        for j, entry_m in lane.succ:
            if use[j]:
                n_j = first[j + 1] - first[j]
                suc_u.append(np.array([b - 1]))
                suc_v.append(np.array([first[j] + min(int(entry_m / (lanes[j].arc[-1] / n_j)), n_j - 1)]))
        if lane.left >= 0 and use[lane.left]:
            for src, dst, flip in ((i, lane.left, False), (lane.left, i, True)):
                u, v = _side_pairs(lanes[src], lanes[dst], first[src], first[src + 1] - first[src], first[dst],
                                   first[dst + 1] - first[dst], ctrs, vecs, road.lane_width_m)
                left_u.append(v if flip else u)
                left_v.append(u if flip else v)
    return MapGraph(ctrs=ctrs, vecs=vecs, turn=turn, control=control, intersect=intersect, lane_of=lane_of,
                    suc=_unique_edges(suc_u, suc_v), left=_unique_edges(left_u, left_v))


def _side_pairs(src: Lane, dst: Lane, f_src: int, n_src: int, f_dst: int, n_dst: int, ctrs: np.ndarray,
                vecs: np.ndarray, width_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Node pairs (u on ``src``, v on ``dst``) abreast of each other on the shared road grid."""
    u = np.arange(f_src, f_src + n_src)
    # midpoint arc length -> reference position -> the other lane's arc length -> its segment
    arc_mid = (np.arange(n_src) + 0.5) * (src.arc[-1] / n_src)
    ref = np.interp(arc_mid, src.arc, np.arange(len(src.pts)) * src.ds) + src.off - dst.off
    inside = (ref >= 0.0) & (ref <= dst.length)
    arc_dst = np.interp(ref, np.arange(len(dst.pts)) * dst.ds, dst.arc)
    v = f_dst + np.clip((arc_dst / (dst.arc[-1] / n_dst)).astype(np.int64), 0, n_dst - 1)
    d = np.hypot(*(ctrs[u] - ctrs[v]).T)
    cos = (vecs[u] * vecs[v]).sum(1) / np.maximum(np.hypot(*vecs[u].T) * np.hypot(*vecs[v].T), 1e-9)
    keep = inside & (d < 1.6 * width_m) & (cos > 0.5)
    return u[keep], v[keep]


def _sorted(edges: np.ndarray) -> np.ndarray:
    order = np.lexsort((edges[1], edges[0]))
    return edges[:, order]


def crop(g: MapGraph, centre: np.ndarray, radius_m: float, num_scales: int, dilate: bool = True) -> LaneGraph:
    """Nodes within ``radius_m`` of ``centre``; relations between kept nodes, dilated after cropping.

    With ``dilate=False`` pre/suc hold only scale 0; :func:`dilate_many` completes many at once.
    """
    keep = np.hypot(*(g.ctrs - centre).T) <= radius_m
    new = np.full(len(keep), -1, np.int64)
    new[keep] = np.arange(int(keep.sum()))
    n = int(keep.sum())

    def remap(e: np.ndarray) -> np.ndarray:
        m = keep[e[0]] & keep[e[1]]
        return _sorted(new[e[:, m]]) if m.any() else np.zeros((2, 0), np.int64)

    suc = [remap(g.suc)]
    if dilate:
        suc = dilate_edges(suc[0], n, num_scales)
    left = remap(g.left)
    return LaneGraph(ctrs_m=g.ctrs[keep], vecs_m=g.vecs[keep], turn=g.turn[keep], control=g.control[keep],
                     intersect=g.intersect[keep], pre=[_sorted(e[::-1].copy()) for e in suc], suc=suc, left=left,
                     right=_sorted(left[::-1].copy()))


def dilate_many(graphs: list[LaneGraph], num_scales: int) -> None:
    """Dilate the scale-0 pre/suc relations of many graphs in one :func:`dilate_edges` call, in place.

    Powers of a block-diagonal matrix are block-diagonal, so dilating the disjoint union and
    splitting it gives each graph exactly its own dilation (and one call instead of hundreds).
    """
    sizes = np.array([g.num_nodes for g in graphs], np.int64)
    offs = np.concatenate([[0], np.cumsum(sizes)])
    union = np.concatenate([g.suc[0] + o for g, o in zip(graphs, offs[:-1])], axis=1)
    for k, e in enumerate(dilate_edges(union, int(offs[-1]), num_scales)):
        cut = np.searchsorted(e[0], offs)  # dilate_edges sorts by row
        for i, g in enumerate(graphs):
            part = e[:, cut[i]:cut[i + 1]] - offs[i]
            if k == 0:
                g.suc, g.pre = [], []
            g.suc.append(part)
            g.pre.append(_sorted(part[::-1].copy()))
