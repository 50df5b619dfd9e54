"""Lane graphs from lane centrelines, as LaneGCN builds them (Liang et al., ECCV 2020, Sec. 3.2).

Each lane's centreline polyline is cut into segments between consecutive points; a segment is one
node (midpoint ``ctrs_m``, vector ``vecs_m``). Successor relation at one step: the next segment of
the same lane, and the first segment of each successor lane after a lane's last segment;
predecessor likewise from the predecessor lists. Multi-scale relations are the dilations
(:func:`trajrobust.datasets.scenario.dilate_edges`). Left/right: each node's nearest node on its
lane's left (right) neighbour lane, kept when closer than 6 m and within 45 degrees of direction
(LaneGCN's ``cross_dist`` and angle rule). Shared by the Argoverse 1 and Argoverse 2 adapters.
"""

from __future__ import annotations

import numpy as np

from trajrobust.datasets.scenario import LaneGraph, dilate_edges

CROSS_DIST_M = 6.0  # LaneGCN's cross_dist for left/right neighbours
CROSS_ANGLE_RAD = 0.25 * np.pi


def links_to_pairs(lane_ids: np.ndarray, src_idx: np.ndarray, dst_ids: np.ndarray) -> np.ndarray:
    """(2, P) lane-index pairs [src, dst] for links src -> lane id ``dst_ids``; links to lane ids that
    are not in ``lane_ids`` (outside the local map) are dropped."""
    src_idx = np.asarray(src_idx, np.int64)
    dst_ids = np.asarray(dst_ids, np.int64)
    if src_idx.size == 0 or lane_ids.size == 0:
        return np.zeros((2, 0), np.int64)
    order = np.argsort(lane_ids, kind="stable")
    sorted_ids = lane_ids[order]
    pos = np.clip(np.searchsorted(sorted_ids, dst_ids), 0, len(sorted_ids) - 1)
    found = sorted_ids[pos] == dst_ids
    return np.stack([src_idx[found], order[pos[found]]]).astype(np.int64)


def resample_polyline(pts: np.ndarray, n: int) -> np.ndarray:
    """``n`` points evenly spaced by arc length along the polyline ``pts`` (M, 2), ends kept."""
    seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    if s[-1] <= 0:
        return np.repeat(pts[:1], n, axis=0)
    t = np.linspace(0.0, s[-1], n)
    return np.stack([np.interp(t, s, pts[:, 0]), np.interp(t, s, pts[:, 1])], axis=1)


def midline(left: np.ndarray, right: np.ndarray) -> np.ndarray:
    """Centreline as the midline of two lane boundaries, both resampled to the larger point count."""
    n = max(len(left), len(right))
    return 0.5 * (resample_polyline(left, n) + resample_polyline(right, n))


def _side_edges(ctrs: np.ndarray, vecs: np.ndarray, first: np.ndarray, count: np.ndarray,
                pairs: np.ndarray) -> np.ndarray:
    """Node edges [u, v]: v is the nearest node of lane j to node u of lane i, for pairs (i, j)."""
    if pairs.shape[1] == 0:
        return np.zeros((2, 0), np.int64)
    # padded (pair, node of i, node of j) distance blocks: no per-pair loop, no sort; padding
    # points at an extra node far away so it is never the nearest
    n = ctrs.shape[0]
    cx, cy = np.append(ctrs[:, 0], 1e18), np.append(ctrs[:, 1], 1e18)
    a, b = count[pairs[0]], count[pairs[1]]
    ia, jb = np.arange(a.max()), np.arange(b.max())
    ok_u = ia[None, :] < a[:, None]
    u = np.where(ok_u, first[pairs[0]][:, None] + ia[None, :], n)  # (P, A)
    v = np.where(jb[None, :] < b[:, None], first[pairs[1]][:, None] + jb[None, :], n)  # (P, B)
    dx = cx[u][:, :, None] - cx[v][:, None, :]
    dy = cy[u][:, :, None] - cy[v][:, None, :]
    d = dx * dx + dy * dy  # squared distance (P, A, B)
    best = d.argmin(axis=2)  # (P, A)
    dist = np.sqrt(np.take_along_axis(d, best[..., None], axis=2)[..., 0][ok_u])
    uu = u[ok_u]
    vv = np.take_along_axis(v, best, axis=1)[ok_u]
    if np.unique(uu).size != uu.size:  # a lane with several neighbours on one side: nearest overall
        order = np.lexsort((dist, uu))
        uu, vv, dist = uu[order], vv[order], dist[order]
        keep = np.concatenate([[True], uu[1:] != uu[:-1]])
        uu, vv, dist = uu[keep], vv[keep], dist[keep]
    t1 = np.arctan2(vecs[uu, 1], vecs[uu, 0])
    t2 = np.arctan2(vecs[vv, 1], vecs[vv, 0])
    dtheta = np.abs((t1 - t2 + np.pi) % (2 * np.pi) - np.pi)
    keep = (dist < CROSS_DIST_M) & (dtheta < CROSS_ANGLE_RAD)
    order = np.argsort(uu[keep], kind="stable")
    return np.stack([uu[keep][order], vv[keep][order]]).astype(np.int64)


def turns_from_centerlines(polylines: list[np.ndarray], angle_rad: float) -> np.ndarray:
    """(L, 2) one-hot [left, right]: a lane whose centreline turns by more than ``angle_rad`` in
    total (sum of the heading changes between its segments, zero-length segments ignored)."""
    out = np.zeros((len(polylines), 2))
    if not polylines:
        return out
    npts = np.array([len(p) for p in polylines])
    pts = np.concatenate(polylines, axis=0)
    vec = np.diff(pts, axis=0)
    lane = np.repeat(np.arange(len(polylines)), npts)[:-1]
    keep = (lane == np.repeat(np.arange(len(polylines)), npts)[1:]) & (np.hypot(vec[:, 0], vec[:, 1]) > 1e-6)
    vec, lane = vec[keep], lane[keep]
    ang = np.arctan2(vec[:, 1], vec[:, 0])
    same = lane[1:] == lane[:-1]
    change = ((np.diff(ang) + np.pi) % (2 * np.pi) - np.pi)[same]
    total = np.bincount(lane[1:][same], weights=change, minlength=len(polylines))
    out[total > angle_rad, 0] = 1.0
    out[total < -angle_rad, 1] = 1.0
    return out


def _edge_keys(edges: np.ndarray) -> np.ndarray:
    return np.unique(edges[0].astype(np.int64) << 32 | edges[1].astype(np.int64))


def _same_edges(a: np.ndarray, b: np.ndarray) -> bool:
    ka, kb = _edge_keys(a), _edge_keys(b)
    return ka.shape == kb.shape and bool((ka == kb).all())


def _transposed(dilated: list[np.ndarray]) -> list[np.ndarray]:
    """Edge lists of (A^T)^k from those of A^k, sorted as :func:`dilate_edges` sorts them.

    When the predecessor lists are exactly the successor lists reversed (a consistent map),
    (A^T)^(2^k) = (A^(2^k))^T, so one dilation serves both relations.
    """
    out = []
    for e in dilated:
        order = np.lexsort((e[0], e[1]))
        out.append(np.stack([e[1][order], e[0][order]]))
    return out


def build_lane_graph(polylines: list[np.ndarray], pre_pairs: np.ndarray, suc_pairs: np.ndarray,
                     left_pairs: np.ndarray, right_pairs: np.ndarray, turn: np.ndarray, control: np.ndarray,
                     intersect: np.ndarray, num_scales: int) -> LaneGraph:
    """LaneGCN lane graph from per-lane centrelines (each (M_i >= 2, 2)) and lane-level relations.

    ``pre_pairs`` (2, P) holds lane indices [i, j] where lane j precedes lane i; ``suc_pairs`` [i, j]
    where j succeeds i; ``left_pairs``/``right_pairs`` [i, j] where j is i's left/right neighbour.
    ``turn`` (L, 2) one-hot [left, right], ``control`` and ``intersect`` (L,) are per lane.
    """
    num_lanes = len(polylines)
    if num_lanes == 0:
        empty = np.zeros((2, 0), np.int64)
        return LaneGraph(np.zeros((0, 2)), np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0), np.zeros(0),
                         [empty] * num_scales, [empty] * num_scales, empty, empty)
    npts = np.array([len(p) for p in polylines], np.int64)
    pts = np.concatenate(polylines, axis=0).astype(np.float64)
    count = npts - 1  # segments per lane
    first = np.cumsum(count) - count
    # segment j of lane i runs from point (pt_first[i] + j) to the next point
    pt_first = np.cumsum(npts) - npts
    lane_of = np.repeat(np.arange(num_lanes), count)
    start_pt = pt_first[lane_of] + (np.arange(count.sum()) - first[lane_of])
    p0, p1 = pts[start_pt], pts[start_pt + 1]
    ctrs, vecs = 0.5 * (p0 + p1), p1 - p0
    n = int(count.sum())
    last = first + count - 1

    seg = np.arange(n)
    inner = seg[seg != last[lane_of]]  # segments with a next segment in their own lane
    suc0 = np.concatenate([np.stack([inner, inner + 1]),
                           np.stack([last[suc_pairs[0]], first[suc_pairs[1]]])], axis=1)
    pre0 = np.concatenate([np.stack([inner + 1, inner]),
                           np.stack([first[pre_pairs[0]], last[pre_pairs[1]]])], axis=1)
    suc = dilate_edges(suc0, n, num_scales)
    pre = _transposed(suc) if _same_edges(pre0, suc0[::-1]) else dilate_edges(pre0, n, num_scales)
    return LaneGraph(
        ctrs_m=ctrs, vecs_m=vecs,
        turn=np.asarray(turn, np.float64)[lane_of], control=np.asarray(control, np.float64)[lane_of],
        intersect=np.asarray(intersect, np.float64)[lane_of],
        pre=pre, suc=suc,
        left=_side_edges(ctrs, vecs, first, count, left_pairs),
        right=_side_edges(ctrs, vecs, first, count, right_pairs))
