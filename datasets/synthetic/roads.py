"""Road networks of the synthetic world: lanes, carriageways (straight, curved), merges.

A :class:`Lane` is a centreline sampled on its road's reference grid: lanes of one road share the
grid (``ds`` metres of reference arc length per point, first point at reference position ``off``),
so a vehicle changing lanes keeps its reference position and only its lateral offset moves. On a
curve the metric length per grid step differs between lanes (``fac``); the simulation converts.

Intersections live in :mod:`trajrobust.datasets.synthetic.intersection`; this module holds the
shared types and the carriageway and merge builders. Every builder takes a numpy Generator and
returns a :class:`RoadMap` whose lanes also carry what the simulation needs: driving successors per
manoeuvre, where lane changes are allowed, virtual stops (red lights, lane ends) and the zone
where a prediction target may be.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property

import numpy as np

from trajrobust.datasets.synthetic.geometry import (
    arc_length,
    curvature,
    hermite,
    integrate_curvature,
    left_normal,
    resample,
    self_clearance_ok,
    tangents,
)

# Movements at a branch, the column order of Lane.next_move / Lane.need.
MOVE_STRAIGHT, MOVE_LEFT, MOVE_RIGHT = 0, 1, 2
TURN_NONE, TURN_LEFT, TURN_RIGHT = 0, 1, 2
A_LAT_REF = 2.5  # m/s^2: lateral acceleration the lanes' curve speed limits assume
GRID_M = 1.0  # reference spacing of lane points
B_PLAN_REF = 1.2  # m/s^2: planning deceleration for curves of a driver accepting A_LAT_REF


@dataclass
class Lane:
    """One lane centreline and its driving attributes (lane ids index RoadMap.lanes)."""

    pts: np.ndarray  # (P, 2) world frame, on the road grid
    road: int  # lanes of one road share the grid
    ds: float = GRID_M  # reference metres per grid step
    off: float = 0.0  # reference position of point 0 on the road grid
    left: int = -1  # same-direction neighbour lanes on the same road
    right: int = -1
    succ: list[tuple[int, float]] = field(default_factory=list)  # graph successors: (lane, entry arc length m)
    next_move: tuple[int, int, int] = (-1, -1, -1)  # driving successor per movement (straight, left, right)
    need: tuple[int, int, int] = (0, 0, 0)  # lane change a movement requires here: +1 left, -1 right
    default_move: int = MOVE_STRAIGHT  # movement taken when a required lane change failed
    turn: int = TURN_NONE
    intersect: bool = False
    control: bool = False
    lc_lo: float = 1.0  # lane changes from/into this lane allowed for lane positions in [lc_lo, lc_hi]
    lc_hi: float = -1.0
    lc_target_ok: bool = True  # may a vehicle change into this lane
    stop_s: float = float("inf")  # virtual stationary obstacle (stop line, lane end) at this lane position
    zone_lo: float = 1.0  # a prediction target's last observed lane position must lie in [zone_lo, zone_hi]
    zone_hi: float = -1.0

    @property
    def length(self) -> float:
        """Length in reference metres (the simulation's lane coordinate)."""
        return (len(self.pts) - 1) * self.ds

    # Derived arrays, computed once: ``pts`` must not change after a builder has finished the map.
    @cached_property
    def fac(self) -> np.ndarray:
        """Metric metres per reference metre at each point."""
        d = np.diff(self.pts, axis=0)
        seg = np.hypot(d[:, 0], d[:, 1])
        return np.concatenate([seg[:1], 0.5 * (seg[1:] + seg[:-1]), seg[-1:]]) / self.ds

    @cached_property
    def vlim(self) -> np.ndarray:
        """Curve speed limit (m/s) at each point for lateral acceleration A_LAT_REF."""
        kappa = np.abs(curvature(self.pts))
        # a short running max keeps the limit from dipping between grid points
        k = kappa.copy()
        k[1:] = np.maximum(k[1:], kappa[:-1])
        k[:-1] = np.maximum(k[:-1], kappa[1:])
        return np.minimum(np.sqrt(A_LAT_REF / np.maximum(k, 1e-4)), 60.0)

    @cached_property
    def speed_envelope_sq(self) -> np.ndarray:
        """Squared speed (m^2/s^2) from which a driver braking at B_PLAN_REF still meets every curve
        limit ahead on this lane: min over points q >= p of vlim_q^2 + 2 B (arc_q - arc_p)."""
        key = self.vlim ** 2 + 2 * B_PLAN_REF * self.arc
        return np.minimum.accumulate(key[::-1])[::-1] - 2 * B_PLAN_REF * self.arc

    @cached_property
    def tangents(self) -> np.ndarray:
        return tangents(self.pts)

    @cached_property
    def arc(self) -> np.ndarray:
        """Cumulative metric arc length (P,)."""
        return arc_length(self.pts)


@dataclass
class RoadMap:
    """The lanes of one scene and the scene's parameters."""

    kind: str  # straight | curve | intersection | merge
    lanes: list[Lane]
    lane_width_m: float
    speed_limit: float  # m/s, drivers' desired speeds scatter around it
    meta: dict = field(default_factory=dict)

    def add(self, lane: Lane) -> int:
        self.lanes.append(lane)
        return len(self.lanes) - 1


def carriageway(ref: np.ndarray, n_lanes: int, width: float, road: int, first_id: int,
                d_left_edge: float | None = None) -> list[Lane]:
    """``n_lanes`` parallel lanes along the reference polyline (same direction), left to right.

    Lane k sits ``d_left_edge - (k + 0.5) * width`` to the left of the reference (default: the
    carriageway is centred on it). Neighbour ids assume the lanes get ids first_id, first_id+1, ...
    """
    if d_left_edge is None:
        d_left_edge = n_lanes * width / 2
    normal = left_normal(tangents(ref))
    lanes = []
    for k in range(n_lanes):
        d = d_left_edge - (k + 0.5) * width
        lanes.append(Lane(pts=ref + d * normal, road=road,
                          left=first_id + k - 1 if k > 0 else -1,
                          right=first_id + k + 1 if k < n_lanes - 1 else -1))
    return lanes


def curvy_profile(rng: np.random.Generator, length_m: float, r_min: float = 45.0, r_max: float = 260.0) -> np.ndarray:
    """Curvature every GRID_M metres: arcs of random radius and sign with smooth (clothoid) joins."""
    n = int(length_m / GRID_M) + 1
    kappa = np.zeros(n)
    pos = int(rng.uniform(20, 80) / GRID_M)
    sign = rng.choice([-1.0, 1.0])
    while pos < n:
        piece = int(rng.uniform(40, 140) / GRID_M)
        if rng.random() < 0.2:
            k = 0.0
        else:
            sign = -sign if rng.random() < 0.65 else sign
            k = sign / np.exp(rng.uniform(np.log(r_min), np.log(r_max)))
        kappa[pos:pos + piece] = k
        pos += piece
    box = int(rng.uniform(20, 45) / GRID_M)
    return np.convolve(np.pad(kappa, box, mode="edge"), np.ones(box) / box, mode="same")[box:-box]


def _reference(rng: np.random.Generator, length_m: float, curvy: bool, r_min: float = 45.0,
               r_max: float = 260.0) -> np.ndarray:
    origin = rng.uniform(-800.0, 800.0, size=2)
    theta0 = rng.uniform(-np.pi, np.pi)
    for _ in range(50):
        kappa = curvy_profile(rng, length_m, r_min, r_max) if curvy else np.zeros(int(length_m / GRID_M) + 1)
        pts, theta = integrate_curvature(kappa, GRID_M, origin, theta0)
        if not curvy or (np.ptp(theta) < 0.9 * np.pi and self_clearance_ok(pts)):
            return pts
    return pts  # fifty rejections in a row does not happen in practice; the last try is still a road


ROAD_LENGTH_M = 440.0
ZONE_BEHIND_M, ZONE_AHEAD_M = 130.0, 190.0  # target zone keeps the map around and ahead of it


def road_map(rng: np.random.Generator, kind: str) -> RoadMap:
    """A one-way carriageway of 2-4 lanes, straight or curved, sometimes with an opposite one."""
    curvy = kind == "curve"
    n = int(rng.integers(2, 5))
    w = float(rng.uniform(3.3, 3.8))
    ref = _reference(rng, ROAD_LENGTH_M, curvy)
    limit = float(rng.uniform(13.0, 24.0) if curvy else rng.uniform(14.0, 28.0))
    m = RoadMap(kind=kind, lanes=[], lane_width_m=w, speed_limit=limit, meta={"lanes": n})
    for lane in carriageway(ref, n, w, road=0, first_id=0):
        lane.lc_lo, lane.lc_hi = 0.0, lane.length
        lane.zone_lo, lane.zone_hi = ZONE_BEHIND_M, lane.length - ZONE_AHEAD_M
        m.add(lane)
    if rng.random() < 0.5:  # oncoming carriageway beyond a median: more neighbours, no interaction
        n_opp = int(rng.integers(1, 3))
        median = float(rng.uniform(0.5, 3.0))
        opp = carriageway(ref, n_opp, w, road=1, first_id=len(m.lanes), d_left_edge=n * w / 2 + median + n_opp * w)
        # driving the other way: reverse the points, and the rightmost of the list is their leftmost
        first = len(m.lanes)
        for k, lane in enumerate(reversed(opp)):
            lane.pts = lane.pts[::-1].copy()
            lane.left = first + k - 1 if k > 0 else -1
            lane.right = first + k + 1 if k < n_opp - 1 else -1
            lane.lc_lo, lane.lc_hi = 0.0, lane.length
            lane.zone_lo, lane.zone_hi = ZONE_BEHIND_M, lane.length - ZONE_AHEAD_M
            m.add(lane)
        m.meta["oncoming_lanes"] = n_opp
    return m


def merge_map(rng: np.random.Generator) -> RoadMap:
    """A 2-3 lane carriageway with an on-ramp: ramp -> acceleration lane (ends) -> taper.

    Vehicles on the acceleration lane must change left before it ends (a virtual stop at its
    end); in the lane graph the taper's successor is the rightmost main lane, a true merge.
    """
    n = int(rng.integers(2, 4))
    w = float(rng.uniform(3.4, 3.8))
    ref = _reference(rng, ROAD_LENGTH_M, curvy=rng.random() < 0.5, r_min=250.0, r_max=900.0)
    limit = float(rng.uniform(16.0, 26.0))
    m = RoadMap(kind="merge", lanes=[], lane_width_m=w, speed_limit=limit, meta={"lanes": n})
    main = carriageway(ref, n, w, road=0, first_id=0)
    for lane in main:
        lane.lc_lo, lane.lc_hi = 0.0, lane.length
        m.add(lane)
    ka = int(rng.uniform(150.0, 200.0) / GRID_M)
    kb = ka + int(rng.uniform(90.0, 150.0) / GRID_M)
    acc_full = carriageway(ref, n + 1, w, road=0, first_id=0, d_left_edge=n * w / 2)[n]  # one lane further right
    acc = Lane(pts=acc_full.pts[ka:kb + 1].copy(), road=0, off=ka * GRID_M, left=n - 1,
               need=(1, 1, 1), lc_target_ok=False)
    acc.lc_lo, acc.lc_hi = 5.0, acc.length - 3.0
    acc.stop_s = acc.length - 1.0
    acc_id = m.add(acc)
    m.lanes[n - 1].right = acc_id
    # ramp: from a point off to the right, joining the acceleration lane's start tangentially
    t_a = tangents(acc.pts)[0]
    ramp_len = rng.uniform(70.0, 110.0)
    side = rng.uniform(12.0, 25.0)
    p0 = acc.pts[0] - t_a * ramp_len - left_normal(t_a) * side
    h_a = float(np.arctan2(t_a[1], t_a[0]))
    # heading in towards the road, aimed so the ramp bends halfway (no S-bend at its end)
    h0 = h_a + float(np.arctan2(side, rng.uniform(0.45, 0.6) * ramp_len))
    ramp = free_lane(hermite(p0, h0, acc.pts[0], h_a), road=2, next_move=(acc_id,) * 3, succ=[(acc_id, 0.0)])
    ramp_id = m.add(ramp)
    # taper: from the acceleration lane's end into the rightmost main lane
    k_join = kb + int(rng.uniform(30.0, 45.0) / GRID_M)
    right_main = m.lanes[n - 1]
    t_b = tangents(acc.pts)[-1]
    t_j = tangents(right_main.pts)[k_join]
    taper = free_lane(hermite(acc.pts[-1], float(np.arctan2(t_b[1], t_b[0])), right_main.pts[k_join],
                              float(np.arctan2(t_j[1], t_j[0]))), road=3,
                      next_move=(n - 1,) * 3, succ=[(n - 1, float(arc_length(right_main.pts)[k_join]))])
    taper_id = m.add(taper)
    acc.succ = [(taper_id, 0.0)]
    # targets: around the merge, on the main lanes, the acceleration lane and the end of the ramp
    for lane in m.lanes[:n]:
        lane.zone_lo, lane.zone_hi = ka * GRID_M - 40.0, kb * GRID_M + 10.0
    acc.zone_lo, acc.zone_hi = 0.0, acc.length
    ramp.zone_lo, ramp.zone_hi = ramp.length - 25.0, ramp.length
    m.meta.update({"ramp": ramp_id, "acc": acc_id, "taper": taper_id})
    return m


def free_lane(fine_pts: np.ndarray, road: int, **kw) -> Lane:
    """A lane with its own grid (ramps, connectors): resampled to about GRID_M, ds = exact spacing."""
    pts = resample(fine_pts, GRID_M)
    return Lane(pts=pts, road=road, ds=float(arc_length(pts)[-1]) / (len(pts) - 1), **kw)


__all__ = ["Lane", "RoadMap", "road_map", "merge_map", "carriageway", "free_lane", "MOVE_STRAIGHT", "MOVE_LEFT",
           "MOVE_RIGHT", "TURN_NONE", "TURN_LEFT", "TURN_RIGHT", "A_LAT_REF", "GRID_M"]
