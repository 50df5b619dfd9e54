"""Lane graphs from lane centrelines, as LaneGCN builds them (Liang et al., ECCV 2020, Sec. 3.2).

Each lane's centreline polyline is cut into segments between consecutive points; a segment is one
node (midpoint ``ctrs_m``, vector ``vecs_m``). Successor relation at one step: the next segment of
the same lane, and the first segment of each successor lane after a lane's last segment;
predecessor likewise from the predecessor lists. Multi-scale relations are the dilations
(:func:`trajrobust.datasets.scenario.dilate_edges`). Left/right: each node's nearest node on its
lane's left (right) neighbour lane, kept when closer than 6 m and within 45 degrees of direction
(LaneGCN's ``cross_dist`` and angle rule; equally near nodes, within rounding, go to the first
along the neighbour lane). Shared by the Argoverse 1 and Argoverse 2 adapters.
"""

from __future__ import annotations

import numpy as np

from trajrobust.datasets.ragged import offsets, ragged_arange
from trajrobust.datasets.scenario import LaneGraph, dilate_edges

CROSS_DIST_M = 6.0  # LaneGCN's cross_dist for left/right neighbours
CROSS_ANGLE_RAD = 0.25 * np.pi
TIE_M2 = 1e-9  # squared distances this close are a tie (rounding error is about 1e-12 m^2)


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


def resample_polylines(pts: np.ndarray, counts: np.ndarray, n: np.ndarray) -> np.ndarray:
    """:func:`resample_polyline` of many polylines at once: polyline i is ``counts[i]`` consecutive
    points of ``pts`` and gets ``n[i]`` points; returns them concatenated (sum(n), 2).

    One ``np.interp`` over all polylines laid end to end along one arc-length axis, each shifted
    past the previous one by a 1 m gap so no sample interpolates across two polylines (equal to the
    one-at-a-time result up to floating-point rounding)."""
    pts = np.asarray(pts, np.float64)
    counts, n = np.asarray(counts, np.int64), np.asarray(n, np.int64)
    k = len(counts)
    start = offsets(counts)
    seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    seg[start[1:] - 1] = 1.0  # the step from one polyline's last point to the next one's first: the gap
    s = np.concatenate([[0.0], np.cumsum(seg)])
    s0, length = s[start], s[start + counts - 1] - s[start]
    piece = np.repeat(np.arange(k), n)
    step = np.arange(int(n.sum())) - offsets(n)[piece]  # 0 .. n_i - 1 within each polyline
    t = s0[piece] + length[piece] * (step / (n[piece] - 1))
    return np.stack([np.interp(t, s, pts[:, 0]), np.interp(t, s, pts[:, 1])], axis=1)


def midlines(boundaries: np.ndarray, counts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """:func:`midline` of many lanes at once: polylines ``2k`` and ``2k + 1`` of ``boundaries``
    (concatenated, ``counts`` points each) are lane k's two boundaries. Returns the midlines
    concatenated and their point counts."""
    counts = np.asarray(counts, np.int64)
    n = np.maximum(counts[0::2], counts[1::2])
    res = resample_polylines(boundaries, counts, np.repeat(n, 2))  # both boundaries to n_k points
    first = offsets(2 * n)  # lane k's left boundary, then its right one
    return 0.5 * (res[ragged_arange(first, n)] + res[ragged_arange(first + n, n)]), n


def _side_edges(ctrs: np.ndarray, vecs: np.ndarray, first: np.ndarray, count: np.ndarray,
                pairs: np.ndarray) -> np.ndarray:
    """Node edges [u, v]: v is the nearest node of lane j to node u of lane i, for pairs (i, j)."""
    return _side_edges_multi(ctrs, vecs, first, count, [pairs])[0]


def _side_edges_multi(ctrs: np.ndarray, vecs: np.ndarray, first: np.ndarray, count: np.ndarray,
                      pair_sets: list[np.ndarray]) -> list[np.ndarray]:
    """:func:`_side_edges` for several relations (left, right) in one vectorised pass."""
    sizes = [p.shape[1] for p in pair_sets]
    if sum(sizes) == 0:
        return [np.zeros((2, 0), np.int64) for _ in pair_sets]
    pairs = np.concatenate(pair_sets, axis=1)
    rel = np.repeat(np.arange(len(pair_sets)), sizes)
    # padded (pair, node of i, node of j) distance blocks: no per-pair loop, no sort; padding
    # points at an extra node far away so it is never the nearest
    n = ctrs.shape[0]
    cx, cy = np.append(ctrs[:, 0], 1e18), np.append(ctrs[:, 1], 1e18)
    a, b = count[pairs[0]], count[pairs[1]]
    ia, jb = np.arange(a.max()), np.arange(b.max())
    ok_u = ia[None, :] < a[:, None]
    u = np.where(ok_u, first[pairs[0]][:, None] + ia[None, :], n)  # (P, A)
    v = np.where(jb[None, :] < b[:, None], first[pairs[1]][:, None] + jb[None, :], n)  # (P, B)
    # squared distances (P, A, B), in place: fresh blocks this size cost more in page faults than
    # in arithmetic (2.7x slower on real-size maps)
    d = np.subtract(cx[u][:, :, None], cx[v][:, None, :])
    np.multiply(d, d, out=d)
    dy = np.subtract(cy[u][:, :, None], cy[v][:, None, :])
    np.multiply(dy, dy, out=dy)
    d += dy
    # the nearest node, ties within TIE_M2 going to the first along lane j: which of two equally
    # near nodes wins then does not hang on the last bits of the coordinates (fixture and real
    # maps have exact ties where neighbouring lanes are cut at the same places)
    best = (d <= (d.min(axis=2) + TIE_M2)[..., None]).argmax(axis=2)  # (P, A)
    dist = np.sqrt(np.take_along_axis(d, best[..., None], axis=2)[..., 0][ok_u])
    uu = u[ok_u]
    vv = np.take_along_axis(v, best, axis=1)[ok_u]
    rr = np.broadcast_to(rel[:, None], ok_u.shape)[ok_u]
    key = rr * (n + 1) + uu  # one candidate per (relation, u) unless a lane has several neighbours
    order = np.argsort(key, kind="stable")
    key, uu, vv, dist, rr = key[order], uu[order], vv[order], dist[order], rr[order]
    if (key[1:] == key[:-1]).any():  # several neighbour lanes on one side: the nearest overall
        o2 = np.lexsort((dist, key))
        key, uu, vv, dist, rr = key[o2], uu[o2], vv[o2], dist[o2], rr[o2]
        keep = np.concatenate([[True], key[1:] != key[:-1]])
        uu, vv, dist, rr = uu[keep], vv[keep], dist[keep], rr[keep]
    t1 = np.arctan2(vecs[uu, 1], vecs[uu, 0])
    t2 = np.arctan2(vecs[vv, 1], vecs[vv, 0])
    dtheta = np.abs((t1 - t2 + np.pi) % (2 * np.pi) - np.pi)
    keep = (dist < CROSS_DIST_M) & (dtheta < CROSS_ANGLE_RAD)
    uu, vv, rr = uu[keep], vv[keep], rr[keep]  # sorted by (relation, u)
    return [np.stack([uu[rr == k], vv[rr == k]]).astype(np.int64) for k in range(len(pair_sets))]


def turns_flat(pts: np.ndarray, npts: np.ndarray, angle_rad: float) -> np.ndarray:
    """(L, 2) one-hot [left, right] of lanes given as concatenated points ``pts`` with ``npts``
    points per lane: a lane whose centreline turns by more than ``angle_rad`` in total (sum of the
    heading changes between its segments, zero-length segments ignored)."""
    num = len(npts)
    out = np.zeros((num, 2))
    if num == 0:
        return out
    lane_pt = np.repeat(np.arange(num), npts)
    vec = np.diff(pts, axis=0)
    lane = lane_pt[:-1]
    keep = (lane == lane_pt[1:]) & (np.abs(vec).sum(axis=1) > 1e-6)
    vec, lane = vec[keep], lane[keep]
    ang = np.arctan2(vec[:, 1], vec[:, 0])
    same = lane[1:] == lane[:-1]
    change = ((np.diff(ang) + np.pi) % (2 * np.pi) - np.pi)[same]
    total = np.bincount(lane[1:][same], weights=change, minlength=num)
    out[total > angle_rad, 0] = 1.0
    out[total < -angle_rad, 1] = 1.0
    return out


def _edge_set(edges: np.ndarray) -> np.ndarray:
    k = np.sort(edges[0].astype(np.int64) << 32 | edges[1].astype(np.int64))
    return k[np.concatenate([[True], k[1:] != k[:-1]])] if k.size else k


def _same_edges(a: np.ndarray, b: np.ndarray) -> bool:
    ka, kb = _edge_set(a), _edge_set(b)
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
    pts = np.concatenate(polylines, axis=0) if polylines else np.zeros((0, 2))
    return build_lane_graph_flat(pts, np.array([len(p) for p in polylines], np.int64), pre_pairs, suc_pairs,
                                 left_pairs, right_pairs, turn, control, intersect, num_scales)


def build_lane_graph_flat(pts: np.ndarray, npts: np.ndarray, pre_pairs: np.ndarray, suc_pairs: np.ndarray,
                          left_pairs: np.ndarray, right_pairs: np.ndarray, turn: np.ndarray, control: np.ndarray,
                          intersect: np.ndarray, num_scales: int) -> LaneGraph:
    """:func:`build_lane_graph` on concatenated centreline points ``pts`` with ``npts`` per lane."""
    num_lanes = len(npts)
    if num_lanes == 0:
        empty = np.zeros((2, 0), np.int64)
        return LaneGraph(np.zeros((0, 2)), np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0), np.zeros(0),
                         [empty] * num_scales, [empty] * num_scales, empty, empty)
    npts = np.asarray(npts, np.int64)
    pts = np.asarray(pts, np.float64)
    count = npts - 1  # segments per lane
    first = offsets(count)
    n = int(count.sum())
    lane_of = np.repeat(np.arange(num_lanes), count)
    # segment j of lane i runs from point (pt_first[i] + j) to the next point
    start_pt = offsets(npts)[lane_of] + (np.arange(n) - first[lane_of])
    p0, p1 = pts[start_pt], pts[start_pt + 1]
    ctrs, vecs = 0.5 * (p0 + p1), p1 - p0
    last = first + count - 1

    seg = np.arange(n)
    inner = seg[seg != last[lane_of]]  # segments with a next segment in their own lane
    suc0 = np.concatenate([np.stack([inner, inner + 1]),
                           np.stack([last[suc_pairs[0]], first[suc_pairs[1]]])], axis=1)
    pre0 = np.concatenate([np.stack([inner + 1, inner]),
                           np.stack([first[pre_pairs[0]], last[pre_pairs[1]]])], axis=1)
    left, right = _side_edges_multi(ctrs, vecs, first, count, [left_pairs, right_pairs])
    suc = dilate_edges(suc0, n, num_scales)
    pre = _transposed(suc) if _same_edges(pre0, suc0[::-1]) else dilate_edges(pre0, n, num_scales)
    return LaneGraph(
        ctrs_m=ctrs, vecs_m=vecs,
        turn=np.asarray(turn, np.float64)[lane_of], control=np.asarray(control, np.float64)[lane_of],
        intersect=np.asarray(intersect, np.float64)[lane_of],
        pre=pre, suc=suc,
        left=left, right=right)
