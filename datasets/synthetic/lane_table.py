"""The lanes of a synthetic world as flat arrays the traffic simulation indexes per step."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from trajrobust.datasets.synthetic.roads import RoadMap


def quintic(tau: np.ndarray) -> np.ndarray:
    """Smooth 0 -> 1 profile with zero first and second derivatives at both ends."""
    t = np.clip(tau, 0.0, 1.0)
    return t ** 3 * (10 - 15 * t + 6 * t * t)


@dataclass
class LaneTable:
    """Lanes of a batch of scenes, packed; ids are global (scene offsets added)."""

    start: np.ndarray  # (NL,) first point in the flat point arrays
    npts: np.ndarray
    ds: np.ndarray
    length: np.ndarray
    off: np.ndarray
    left: np.ndarray
    right: np.ndarray
    next_move: np.ndarray  # (NL, 3)
    need: np.ndarray  # (NL, 3)
    default_move: np.ndarray
    stop_s: np.ndarray
    lc_lo: np.ndarray
    lc_hi: np.ndarray
    lc_target_ok: np.ndarray
    local: np.ndarray  # index within its scene
    pts: np.ndarray  # (NP, 2)
    fac: np.ndarray  # (NP,)
    env: np.ndarray  # (NP,) squared curve-speed envelope of the lane from each point (Lane.speed_envelope_sq)
    tan: np.ndarray  # (NP, 2)
    max_local: int

    @classmethod
    def pack(cls, roads: list[RoadMap]) -> tuple["LaneTable", np.ndarray]:
        """Pack the lanes of ``roads``; also returns each scene's first global lane id."""
        base = np.cumsum([0] + [len(r.lanes) for r in roads])[:-1]
        lanes = [(b, i, lane) for b, r in zip(base, roads) for i, lane in enumerate(r.lanes)]
        npts = np.array([len(lane.pts) for _, _, lane in lanes], np.int64)
        start = np.concatenate([[0], np.cumsum(npts)[:-1]])

        def gid(b: int, i: int) -> int:
            return int(b + i) if i >= 0 else -1

        return cls(
            start=start, npts=npts,
            ds=np.array([lane.ds for _, _, lane in lanes]),
            length=np.array([lane.length for _, _, lane in lanes]),
            off=np.array([lane.off for _, _, lane in lanes]),
            left=np.array([gid(b, lane.left) for b, _, lane in lanes], np.int64),
            right=np.array([gid(b, lane.right) for b, _, lane in lanes], np.int64),
            next_move=np.array([[gid(b, j) for j in lane.next_move] for b, _, lane in lanes], np.int64).reshape(-1, 3),
            need=np.array([lane.need for _, _, lane in lanes], np.int64).reshape(-1, 3),
            default_move=np.array([lane.default_move for _, _, lane in lanes], np.int64),
            stop_s=np.array([lane.stop_s for _, _, lane in lanes]),
            lc_lo=np.array([lane.lc_lo for _, _, lane in lanes]),
            lc_hi=np.array([lane.lc_hi for _, _, lane in lanes]),
            lc_target_ok=np.array([lane.lc_target_ok for _, _, lane in lanes]),
            local=np.array([i for _, i, _ in lanes], np.int64),
            pts=np.concatenate([lane.pts for _, _, lane in lanes]),
            fac=np.concatenate([lane.fac for _, _, lane in lanes]),
            env=np.concatenate([lane.speed_envelope_sq for _, _, lane in lanes]),
            tan=np.concatenate([lane.tangents for _, _, lane in lanes]),
            max_local=max(len(r.lanes) for r in roads),
        ), base

    def locate(self, lane: np.ndarray, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Flat index of the grid step containing ``s`` and the fraction along it (extrapolates at ends)."""
        lane = np.maximum(lane, 0)
        ds = self.ds[lane]
        k = np.clip(np.floor(s / ds), 0, self.npts[lane] - 2).astype(np.int64)
        return self.start[lane] + k, s / ds - k

    def point(self, lane: np.ndarray, s: np.ndarray) -> np.ndarray:
        """Position at lane position ``s``: Catmull-Rom inside the lane, linear beyond its ends."""
        lane = np.maximum(lane, 0)
        idx, frac = self.locate(lane, s)
        first, last = self.start[lane], self.start[lane] + self.npts[lane] - 1
        p1, p2 = self.pts[idx], self.pts[idx + 1]
        # beyond a lane's end points, phantom points continue it straight (uniform speed at the ends)
        p0 = np.where((idx > first)[..., None], self.pts[np.maximum(idx - 1, first)], 2 * p1 - p2)
        p3 = np.where((idx + 1 < last)[..., None], self.pts[np.minimum(idx + 2, last)], 2 * p2 - p1)
        t = np.clip(frac, 0.0, 1.0)[..., None]
        spline = 0.5 * (2 * p1 + (p2 - p0) * t + (2 * p0 - 5 * p1 + 4 * p2 - p3) * t ** 2
                        + (3 * p1 - p0 - 3 * p2 + p3) * t ** 3)
        return spline + (frac[..., None] - t) * (p2 - p1)

    def nearest(self, lane: np.ndarray, s: np.ndarray) -> np.ndarray:
        """Flat index of the grid point nearest to ``s`` (clamped to the lane)."""
        lane = np.maximum(lane, 0)
        k = np.clip(np.rint(s / self.ds[lane]), 0, self.npts[lane] - 1).astype(np.int64)
        return self.start[lane] + k
