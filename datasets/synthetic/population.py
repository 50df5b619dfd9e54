"""Initial vehicles and their drivers for one scene of the synthetic world.

Drivers follow the Intelligent Driver Model (Treiber et al. 2000) with a desired time headway drawn
from the log-normal prior of docs/METHOD.md §5 (LogNormal(mu=0.0682, sigma=0.647), the SSAT
paper's fit on Argoverse 1), clipped to [0.5, 3.5] s. Vehicles start with gaps at or above their
equilibrium and speeds they can hold behind their leader, so the simulation starts without
emergency braking; a warm-up before the recorded window settles the rest.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from trajrobust.datasets.synthetic.roads import A_LAT_REF, MOVE_LEFT, MOVE_RIGHT, MOVE_STRAIGHT, RoadMap

HEADWAY_MU, HEADWAY_SIGMA = 0.0682, 0.647
HEADWAY_CLIP_S = (0.5, 3.5)
MAX_VEHICLES = 64


@dataclass
class Population:
    """Initial state (lane position in reference metres, speed m/s) and parameters per vehicle."""

    lane: np.ndarray  # (V,) int, lane ids of the scene's RoadMap
    s: np.ndarray  # (V,) lane position
    v: np.ndarray  # (V,) speed
    move: np.ndarray  # (V,) movement at the next branch (MOVE_*)
    v0: np.ndarray  # desired speed
    headway_s: np.ndarray  # IDM desired time headway T
    a_max: np.ndarray  # IDM maximum acceleration
    b_comf: np.ndarray  # IDM comfortable deceleration
    s0: np.ndarray  # IDM minimum bumper gap
    length: np.ndarray  # vehicle length
    a_lat: np.ndarray  # lateral acceleration the driver accepts in curves
    lc_dur_s: np.ndarray  # duration of a lane change
    b_safe: np.ndarray  # deceleration a lane change may impose on the new follower (and itself)
    plan_dir: np.ndarray  # (V,) int: planned lane change, +1 left, -1 right, 0 none
    plan_t: np.ndarray  # (V,) int: simulation step from which the planned change is attempted

    def __len__(self) -> int:
        return int(self.lane.shape[0])


def draw_headways(rng: np.random.Generator, n: int) -> np.ndarray:
    return np.clip(rng.lognormal(HEADWAY_MU, HEADWAY_SIGMA, size=n), *HEADWAY_CLIP_S)


class _Builder:
    """Collects vehicles lane by lane, then draws driver parameters for all at once."""

    def __init__(self, rng: np.random.Generator, road: RoadMap):
        self.rng, self.road = rng, road
        self.rows: list[tuple[int, float, float, int]] = []  # lane, s, speed cap, move
        self.rear: dict[int, tuple[float, float]] = {}  # lane -> (position, speed) of its rearmost vehicle
        self.vlims = {i: lane.vlim for i, lane in enumerate(road.lanes)}

    def _first_obstacle(self, lane_id: int) -> tuple[float, float]:
        """(position, speed) of what the front vehicle of a lane follows: its stop line, or the
        rearmost vehicle already placed on a lane it leads to (fill downstream lanes first)."""
        lane = self.road.lanes[lane_id]
        best = (lane.stop_s, 0.0) if np.isfinite(lane.stop_s) else (np.inf, np.inf)
        for nxt in set(lane.next_move):
            if nxt >= 0 and nxt in self.rear and lane.length + self.rear[nxt][0] < best[0]:
                best = (lane.length + self.rear[nxt][0], self.rear[nxt][1])
        return best

    def _add(self, lane_id: int, s: float, cap: float, move: int) -> None:
        self.rows.append((lane_id, s, cap, move))
        self.rear[lane_id] = (s, cap)

    def fill(self, lane_id: int, s_lo: float, s_hi: float, spacing: tuple[float, float], move_fn=None,
             queue: int = 0) -> None:
        """Vehicles on ``lane_id`` from ``s_hi`` back to ``s_lo``; ``queue`` stopped ones at its stop line."""
        rng, lane = self.rng, self.road.lanes[lane_id]
        limit = self.road.speed_limit
        gap_eq = 2.0 + 0.9 * limit * 1.1 + 4.7
        lead_s, lead_v = self._first_obstacle(lane_id)
        s = min(s_hi, lead_s - 9.0) - rng.uniform(0.0, 12.0)
        if np.isfinite(lane.stop_s):
            for q in range(queue):
                s_q = lane.stop_s - 3.0 - q * rng.uniform(6.8, 7.8)
                if s_q < s_lo or s_q > lead_s - 7.0:
                    break
                self._add(lane_id, s_q, 0.0, move_fn(s_q) if move_fn else MOVE_STRAIGHT)
                lead_s, lead_v, s = s_q, 0.0, s_q - rng.uniform(8.0, 12.0)
        while s >= s_lo:
            bumper = (lead_s - s) * 1.0 - 7.0  # centre distance minus lengths and s0
            cap = np.sqrt(max(lead_v if np.isfinite(lead_v) else 1e3, 0.0) ** 2 + 2 * 1.2 * max(bumper, 0.0))
            k = int(np.clip(round(s / lane.ds), 0, len(lane.pts) - 1))
            cap = float(min(cap, self.vlims[lane_id][k] * 0.95, 1e3))
            self._add(lane_id, s, cap, move_fn(s) if move_fn else MOVE_STRAIGHT)
            lead_s, lead_v = s, cap
            gap = gap_eq * rng.uniform(*spacing)
            if rng.random() < 0.2:
                gap += rng.uniform(15.0, 60.0)
            s -= gap

    def build(self, warmup: int, plan_prob: tuple[float, float] = (0.25, 0.55),
              plan_lane_ok=None) -> Population:
        """Draw drivers and plans. Vehicles likely to be in a target zone at the last observed frame
        plan a lane change with probability ``plan_prob[1]``, started from 1.5 s before to 1 s after
        that frame (so its start is often observed); others with ``plan_prob[0]`` at any time."""
        rng, road = self.rng, self.road
        rows = self.rows
        if len(rows) > MAX_VEHICLES:  # keep a random subset; dropping only widens gaps
            keep = np.sort(rng.choice(len(rows), MAX_VEHICLES, replace=False))
            rows = [rows[i] for i in keep]
        n = len(rows)
        lane = np.array([r[0] for r in rows], np.int64)
        s = np.array([r[1] for r in rows], np.float64)
        cap = np.array([r[2] for r in rows], np.float64)
        move = np.array([r[3] for r in rows], np.int64)
        slow = rng.random(n) < 0.15  # trucks and cautious drivers: the slower leaders others queue behind
        v0 = road.speed_limit * np.where(slow, rng.uniform(0.55, 0.75, n), rng.uniform(0.85, 1.15, n))
        a_lat = rng.uniform(1.8, 3.2, n)
        v = np.minimum(np.minimum(cap * np.sqrt(np.minimum(a_lat / A_LAT_REF, 1.0)), v0) * rng.uniform(0.85, 1.0, n),
                       34.0)
        v = np.where(cap <= 0.0, 0.0, v)
        lanes = road.lanes
        left_ok = np.array([lanes[i].left >= 0 for i in lane], bool)
        right_ok = np.array([lanes[i].right >= 0 and lanes[lanes[i].right].lc_target_ok for i in lane], bool)
        if plan_lane_ok is not None:
            allowed = np.array([plan_lane_ok(i) for i in lane], bool)
            left_ok &= allowed
            right_ok &= allowed
        side = np.where(rng.random(n) < 0.5, 1, -1)
        side = np.where(left_ok & ~right_ok, 1, np.where(right_ok & ~left_ok, -1, side))
        h = warmup + 19  # last observed step
        s_h = s + 0.9 * v * h * 0.1
        zlo = np.array([lanes[i].zone_lo for i in lane]) - 20.0
        zhi = np.array([lanes[i].zone_hi for i in lane]) + 20.0
        focus = (s_h >= zlo) & (s_h <= zhi)
        want = rng.random(n) < np.where(focus, plan_prob[1], plan_prob[0])
        plan_dir = np.where(want & (left_ok | right_ok), side, 0).astype(np.int64)
        plan_t = np.where(focus, rng.integers(h - 15, h + 10, size=n), rng.integers(0, h + 25, size=n))
        return Population(
            lane=lane, s=s, v=v, move=move, v0=v0, headway_s=draw_headways(rng, n),
            a_max=rng.uniform(1.0, 2.2, n), b_comf=rng.uniform(1.5, 2.8, n), s0=rng.uniform(1.5, 2.5, n),
            length=np.where(slow & (rng.random(n) < 0.5), rng.uniform(6.0, 9.0, n), rng.uniform(4.2, 5.2, n)),
            a_lat=a_lat, lc_dur_s=rng.uniform(3.0, 5.5, n), b_safe=rng.uniform(1.5, 2.5, n),
            plan_dir=plan_dir, plan_t=plan_t.astype(np.int64))


def populate(rng: np.random.Generator, road: RoadMap, warmup: int) -> Population:
    """Vehicles for ``road``; ``warmup`` steps are simulated before the recorded window, whose
    20th frame is the last observed one (planned lane changes cluster around it)."""
    b = _Builder(rng, road)
    if road.kind in ("straight", "curve"):
        for i, lane in enumerate(road.lanes):
            b.fill(i, 0.0, lane.length - 15.0, (1.0, 2.2))
        return b.build(warmup)
    if road.kind == "merge":
        meta = road.meta
        for i in range(meta["lanes"]):
            b.fill(i, 0.0, road.lanes[i].length - 15.0, (1.0, 2.4))
        acc = road.lanes[meta["acc"]]
        b.fill(meta["acc"], 0.0, acc.length - 30.0, (0.8, 1.6))
        ramp = road.lanes[meta["ramp"]]
        b.fill(meta["ramp"], 0.0, ramp.length - 5.0, (0.8, 1.6))
        return b.build(warmup, (0.2, 0.4), plan_lane_ok=lambda i: i < meta["lanes"])
    return _populate_intersection(b, road, rng, warmup)


def _populate_intersection(b: _Builder, road: RoadMap, rng: np.random.Generator, warmup: int) -> Population:
    meta = road.meta
    green = meta["green_arm"]
    # downstream first, so every lane's front vehicle starts behind what is already ahead of it
    for ids in meta["out_lanes"].values():
        for i in ids:
            b.fill(i, 0.0, min(road.lanes[i].length - 10.0, 100.0), (1.8, 4.0))
    for i, lane in enumerate(road.lanes):
        if lane.intersect and lane.zone_hi >= lane.zone_lo and rng.random() < 0.5:  # in the junction, from green
            b.fill(i, 0.0, lane.length * rng.uniform(0.3, 1.0), (5.0, 6.0))
    for arm, ids in meta["in_lanes"].items():
        for i in ids:
            lane = road.lanes[i]
            allowed = [mv for mv in (MOVE_STRAIGHT, MOVE_LEFT, MOVE_RIGHT) if lane.next_move[mv] >= 0]
            others = [mv for mv in (MOVE_STRAIGHT, MOVE_LEFT, MOVE_RIGHT)
                      if lane.next_move[mv] < 0 and lane.need[mv] != 0]
            turns = [mv for mv in allowed if mv != MOVE_STRAIGHT]

            def move_fn(s: float, allowed=allowed, others=others, lane=lane, turns=turns) -> int:
                # some drivers are in the wrong lane for their turn and must change lanes first
                if others and s < lane.lc_hi - 40.0 and rng.random() < 0.15:
                    return int(rng.choice(others))
                if turns and len(allowed) > 1 and rng.random() < 0.65:  # shared lanes: turning is common
                    return int(rng.choice(turns))
                return int(rng.choice(allowed))

            if int(arm) == green:
                b.fill(i, 0.0, lane.length - 2.0, (1.0, 2.0), move_fn)
            else:
                b.fill(i, lane.length - 70.0, lane.length, (1.5, 3.5), move_fn, queue=int(rng.integers(0, 3)))
    return b.build(warmup, (0.1, 0.15))
