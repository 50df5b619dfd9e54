"""Signalised three- and four-arm intersections with turn lanes (right-hand traffic).

Each arm has 2-3 incoming lanes ending at a stop line and 2 outgoing lanes. Incoming lanes are
assigned movements as real junctions do: the leftmost lane turns left (sometimes shared with
straight), the rightmost turns right (often shared with straight), middle lanes go straight, so the
lane a vehicle is in tells much of its intent. Connectors inside the junction are Hermite curves
with the ``turn`` attribute and the intersection flag; incoming lanes and connectors carry the
traffic-control flag. One arm has green for the whole scene, the others queue at red (a virtual
stop at their stop lines): conflicting flows never meet, so vehicles never overlap in the junction.
"""

from __future__ import annotations

import numpy as np

from trajrobust.datasets.synthetic.geometry import hermite, left_normal, unit
from trajrobust.datasets.synthetic.roads import (
    GRID_M,
    MOVE_LEFT,
    MOVE_RIGHT,
    MOVE_STRAIGHT,
    TURN_LEFT,
    TURN_NONE,
    TURN_RIGHT,
    Lane,
    RoadMap,
    free_lane,
)

ARM_LENGTH_M = 140.0
TURN_OF_MOVE = {MOVE_STRAIGHT: TURN_NONE, MOVE_LEFT: TURN_LEFT, MOVE_RIGHT: TURN_RIGHT}


def lane_moves(n: int, straight: bool, left: bool, right: bool, rng: np.random.Generator) -> list[set[int]]:
    """Movements allowed from each incoming lane, leftmost first."""
    moves: list[set[int]] = [set() for _ in range(n)]
    for k in range(n):
        if k == 0 and left:
            moves[k].add(MOVE_LEFT)
        if k == n - 1 and right:
            moves[k].add(MOVE_RIGHT)
        if 0 < k < n - 1 or not moves[k]:
            if straight:
                moves[k].add(MOVE_STRAIGHT)
            else:
                moves[k].add(MOVE_LEFT if (k < n / 2 and left) or not right else MOVE_RIGHT)
    if straight:
        if left and n == 2 and rng.random() < 0.45:
            moves[0].add(MOVE_STRAIGHT)
        if right and rng.random() < 0.6:
            moves[n - 1].add(MOVE_STRAIGHT)
        if not any(MOVE_STRAIGHT in m for m in moves):
            moves[n - 1].add(MOVE_STRAIGHT)
    return moves


def _straight_lane(p0: np.ndarray, p1: np.ndarray, road: int) -> Lane:
    n = int(round(np.hypot(*(p1 - p0)) / GRID_M)) + 1
    t = np.linspace(0.0, 1.0, n)[:, None]
    pts = p0 + t * (p1 - p0)
    return Lane(pts=pts, road=road, ds=float(np.hypot(*(p1 - p0))) / (n - 1))


def intersection_map(rng: np.random.Generator) -> RoadMap:
    four = rng.random() < 0.7
    slots = [0, 1, 2, 3]
    if not four:
        slots.remove(int(rng.integers(4)))
    base = rng.uniform(-np.pi, np.pi)
    theta = {a: base + a * np.pi / 2 + rng.uniform(-0.08, 0.08) for a in slots}
    centre = rng.uniform(-800.0, 800.0, size=2)
    w = float(rng.uniform(3.2, 3.7))
    median = float(rng.uniform(0.5, 2.0))
    # three incoming lanes only where a left-turn lane exists: then at most two lanes go straight,
    # one per outgoing lane, so no two connectors of an arm ever share an outgoing lane
    n_in = {a: int(rng.choice([2, 3])) if (a - 1) % 4 in slots else 2 for a in slots}
    n_out = 2
    half = median / 2 + w * max(max(n_in.values()), n_out)
    r_stop = half + float(rng.uniform(6.0, 10.0))
    green = int(rng.choice(slots))
    m = RoadMap(kind="intersection", lanes=[], lane_width_m=w, speed_limit=float(rng.uniform(11.0, 17.0)),
                meta={"arms": len(slots), "green_arm": green, "r_stop_m": r_stop})
    ins: dict[int, list[int]] = {}
    outs: dict[int, list[int]] = {}
    for a in slots:
        u = unit(theta[a])
        nrm = left_normal(u)
        ids = []
        for k in range(n_in[a]):  # incoming: on the +normal side, driving towards the centre
            d = median / 2 + w * (k + 0.5)
            lane = _straight_lane(centre + u * ARM_LENGTH_M + d * nrm, centre + u * r_stop + d * nrm, road=10 + a)
            ids.append(m.add(lane))
        for k, i in enumerate(ids):
            lane = m.lanes[i]
            lane.left = ids[k - 1] if k > 0 else -1
            lane.right = ids[k + 1] if k < len(ids) - 1 else -1
            lane.control = True
            lane.lc_lo, lane.lc_hi = 0.0, lane.length - 30.0
            lane.zone_lo, lane.zone_hi = lane.length - 60.0, lane.length
            if a != green:
                lane.stop_s = lane.length - 0.5
        ins[a] = ids
        ids = []
        for k in range(n_out):  # outgoing: on the -normal side, driving away
            d = -(median / 2 + w * (k + 0.5))
            ids.append(m.add(_straight_lane(centre + u * r_stop + d * nrm, centre + u * ARM_LENGTH_M + d * nrm,
                                            road=20 + a)))
        for k, i in enumerate(ids):
            lane = m.lanes[i]
            lane.left = ids[k - 1] if k > 0 else -1
            lane.right = ids[k + 1] if k < len(ids) - 1 else -1
            lane.lc_lo, lane.lc_hi = 20.0, lane.length
            lane.zone_lo, lane.zone_hi = 0.0, 30.0
        outs[a] = ids
    road = 100
    for a in slots:
        target_arm = {MOVE_STRAIGHT: (a + 2) % 4, MOVE_LEFT: (a - 1) % 4, MOVE_RIGHT: (a + 1) % 4}
        avail = {mv: arm in slots for mv, arm in target_arm.items()}
        moves = lane_moves(n_in[a], avail[MOVE_STRAIGHT], avail[MOVE_LEFT], avail[MOVE_RIGHT], rng)
        for mv in (MOVE_STRAIGHT, MOVE_LEFT, MOVE_RIGHT):
            lanes_mv = [k for k in range(n_in[a]) if mv in moves[k]]
            for rank, k in enumerate(lanes_mv if mv == MOVE_LEFT else lanes_mv[::-1]):
                j = min(rank, n_out - 1) if mv == MOVE_LEFT else max(n_out - 1 - rank, 0)
                src, dst = m.lanes[ins[a][k]], outs[target_arm[mv]][j]
                conn = free_lane(hermite(src.pts[-1], theta[a] + np.pi, m.lanes[dst].pts[0], theta[target_arm[mv]]),
                                 road=road, next_move=(dst,) * 3, succ=[(dst, 0.0)], turn=TURN_OF_MOVE[mv],
                                 intersect=True, control=True)
                road += 1
                if a == green:
                    conn.zone_lo, conn.zone_hi = 0.0, conn.length
                cid = m.add(conn)
                src.succ.append((cid, 0.0))
                nxt = list(src.next_move)
                nxt[mv] = cid
                src.next_move = tuple(nxt)  # type: ignore[assignment]
        for k, i in enumerate(ins[a]):
            lane = m.lanes[i]
            need = []
            for mv in (MOVE_STRAIGHT, MOVE_LEFT, MOVE_RIGHT):
                if mv in moves[k] or not any(mv in mm for mm in moves):
                    need.append(0)
                else:
                    need.append(1 if any(mv in moves[kk] for kk in range(k)) else -1)
            lane.need = tuple(need)  # type: ignore[assignment]
            lane.default_move = MOVE_STRAIGHT if MOVE_STRAIGHT in moves[k] else min(moves[k])
        m.meta.setdefault("lane_moves", {})[str(a)] = [sorted(mm) for mm in moves]
    for a in slots:
        dst = [m.lanes[c].next_move[0] for i in ins[a] for c, _ in m.lanes[i].succ]
        if len(dst) != len(set(dst)):
            raise AssertionError(f"synthetic intersection: two connectors of arm {a} share an outgoing lane")
    m.meta["in_lanes"] = {str(a): v for a, v in ins.items()}
    m.meta["out_lanes"] = {str(a): v for a, v in outs.items()}
    return m
