"""From one simulated scene to one :class:`~trajrobust.datasets.scenario.Scenario`.

The world's truth decides the manoeuvre of every vehicle over the prediction horizon (the 30
future frames): a turn when it drives a turn connector and at least half of that connector's
heading change falls in the future; a lane change when at least half of its lateral shift does;
otherwise straight (which includes following a curved road, slowing for a leader or a red light).
The target is then drawn to balance manoeuvres: a manoeuvre is drawn from the road's mix and a
vehicle doing it is chosen among those that are on the map for all 50 frames, moving, and inside
their lane's target zone (where the map extends around and ahead of them); when no vehicle does it
the choice falls back to the same group, then to any eligible vehicle, and the fallback is counted.
Lane changes more than 10% done at the last observed frame are drawn with a third of the weight.

Observations carry measurement noise (docs/NOISE.md; ``scripts/noise_calibration.py`` measures
it): white tracker jitter along the direction of travel (``NOISE_LON_M``, 10 cm) and across it
(``NOISE_LAT_M``, 3.8 cm), plus a slowly varying AR(1) offset (2.5 cm, correlation 0.95 per step).
The jitter is calibrated on the medians of |longitudinal| and |lateral jerk| (``motion_profile``)
of real vehicle tracks at 2 Hz, where there are many: the ApolloScape train split's vehicle tracks
(1,114 runs, 17,648 frames, dt 0.5 s) have 2.43 and 1.01 m/s^3 (``NOISE_TARGET_2HZ``), and the
synthetic tracks taken every 5th frame match them within 2%. At 10 Hz there is one Argoverse 1
scenario (34586, each track resampled to its mean step as the adapter does): its tracked objects
(AGENT and OTHERS) have medians of 345 and 150 m/s^3 (``NOISE_TARGET_10HZ``, a check), the
synthetic tracks 298 and 118; its ego (AV) track, localised rather than tracked, has 72 and
0.8 m/s^3 and is no target for tracked vehicles. Real tracks have far heavier tails than Gaussian
jitter (p99 / median of |lateral jerk| 17 in ApolloScape, 41 in Argoverse, 4 here), so upper
percentiles, and physical limits computed from them, stay below real data's.

Neighbours are the vehicles within 50 m at the last observed frame (nearest first, capped) plus
up to 3 that left the view earlier; a neighbour is valid at a frame when it is within the 60 m
sensor range, after its track started (some tracks start late) and outside a random occlusion gap.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from trajrobust.datasets.labels import headway_label, lateral_label
from trajrobust.datasets.scenario import Scenario
from trajrobust.datasets.synthetic.geometry import wrap_angle
from trajrobust.datasets.synthetic.lanegraph import crop, map_graph
from trajrobust.datasets.synthetic.population import Population
from trajrobust.datasets.synthetic.roads import TURN_LEFT, TURN_NONE, TURN_RIGHT, RoadMap
from trajrobust.datasets.synthetic.traffic import DT_S, SimRecord

T_HIST, T_FUT = 20, 30
NOISE_AR_M, NOISE_RHO = 0.025, 0.95  # AR(1) offset (not identifiable from the calibration statistics; kept)
NOISE_LON_M, NOISE_LAT_M = 0.10, 0.038  # white jitter along / across the direction of travel (docs/NOISE.md)
# calibration targets (scripts/noise_calibration.py, docs/NOISE.md): medians of |lon jerk| and |lat jerk|
# in m/s^3 of ApolloScape train-split vehicle tracks at 2 Hz (the target) and of the tracked vehicles
# (AGENT and OTHERS) of the one Argoverse 1 sample scenario at 10 Hz (a check)
NOISE_TARGET_2HZ = {"lon_jerk": 2.43, "lat_jerk": 1.01}
NOISE_TARGET_10HZ = {"lon_jerk": 345.0, "lat_jerk": 150.0}
NEIGHBOUR_RADIUS_M, SENSOR_RANGE_M = 50.0, 60.0

MANEUVERS = ("straight", "lane_change_left", "lane_change_right", "turn_left", "turn_right")
GROUP = {"straight": "straight", "lane_change_left": "lane_change", "lane_change_right": "lane_change",
         "turn_left": "turn", "turn_right": "turn"}
# which manoeuvre the target should do, per road kind
MIX = {
    "straight": {"straight": 0.45, "lane_change_left": 0.275, "lane_change_right": 0.275},
    "curve": {"straight": 0.5, "lane_change_left": 0.25, "lane_change_right": 0.25},
    "intersection": {"straight": 0.24, "turn_left": 0.38, "turn_right": 0.38},
    "merge": {"straight": 0.25, "lane_change_left": 0.6, "lane_change_right": 0.15},
}


@dataclass
class ExtractOptions:
    radius_m: float = 70.0
    segment_m: float = 2.5
    num_scales: int = 6
    max_neighbours: int = 16


@dataclass
class SceneTruth:
    """Per-vehicle truth of one scene over the recorded window (V vehicles, 50 frames)."""

    pos: np.ndarray  # (V, 50, 2) noise-free
    noisy: np.ndarray  # (V, 50, 2) as observed
    heading: np.ndarray  # (V, 50) direction of travel (lane tangent when standing)
    active: np.ndarray  # (V, 50) on the map
    full: np.ndarray  # (V,) on the map in all 50 frames
    maneuver: np.ndarray  # (V,) index into MANEUVERS
    lc_in_history: np.ndarray  # (V,) the lane change counted had started by the last observed frame
    lc_progress: np.ndarray  # (V,) its lateral progress 0..1 at the last observed frame


def measurement_noise(rng: np.random.Generator, heading: np.ndarray) -> np.ndarray:
    """(n, steps, 2) for vehicles heading ``heading`` (n, steps): an AR(1) offset of a few cm plus
    white tracker jitter of ``NOISE_LON_M`` along the heading and ``NOISE_LAT_M`` across it."""
    n, steps = heading.shape
    eps = rng.standard_normal((n, steps, 2))
    white = rng.standard_normal((n, steps, 2)) * np.array([NOISE_LON_M, NOISE_LAT_M])
    c, s = np.cos(heading), np.sin(heading)
    out = np.empty((n, steps, 2))
    out[:, 0] = eps[:, 0] * NOISE_AR_M
    k = np.sqrt(1 - NOISE_RHO ** 2) * NOISE_AR_M
    for t in range(1, steps):
        out[:, t] = NOISE_RHO * out[:, t - 1] + k * eps[:, t]
    return out + np.stack([c * white[..., 0] - s * white[..., 1], s * white[..., 0] + c * white[..., 1]], axis=-1)


def scene_truth(road: RoadMap, rec: SimRecord, i: int, n_veh: int, warmup: int, rng: np.random.Generator) -> SceneTruth:
    """Truth of scene ``i`` of a batch record (its first ``n_veh`` vehicle slots)."""
    w = slice(warmup, warmup + T_HIST + T_FUT)
    pos = rec.pos[i, :n_veh, w]
    active = rec.active[i, :n_veh, w]
    lane = rec.lane[i, :n_veh, w]
    vel = np.gradient(pos, DT_S, axis=1)
    moving = np.hypot(vel[..., 0], vel[..., 1]) > 0.3
    tan = rec.tangent[i, :n_veh, w]
    heading = np.where(moving, np.arctan2(vel[..., 1], vel[..., 0]), np.arctan2(tan[..., 1], tan[..., 0]))
    h = T_HIST - 1
    # turns: a turn connector driven in the future with at least half its heading change still to come
    lane_turn = np.array([ln.turn for ln in road.lanes] + [TURN_NONE])
    lane_angle = np.array([_turn_angle(ln.pts) for ln in road.lanes] + [0.0])
    fut_lanes = np.where(lane[:, h + 1:] >= 0, lane[:, h + 1:], len(road.lanes))
    fut_turn = lane_turn[fut_lanes]
    has_turn = (fut_turn != TURN_NONE).any(axis=1)
    first = np.argmax(fut_turn != TURN_NONE, axis=1)
    kind = fut_turn[np.arange(n_veh), first]
    angle = lane_angle[fut_lanes[np.arange(n_veh), first]]
    d_head = wrap_angle(heading[:, -1] - heading[:, h])
    turn_ok = has_turn & (np.sign(d_head) == np.sign(angle)) & (np.abs(d_head) >= 0.5 * np.abs(angle))
    # lane changes: at least half of the lateral shift inside the future
    lcd = rec.lc_dir[i, :n_veh, warmup + h:warmup + T_HIST + T_FUT]
    lcw = rec.lc_w[i, :n_veh, warmup + h:warmup + T_HIST + T_FUT]
    fut = lcd[:, 1:]
    has_lc = (fut != 0).any(axis=1)
    d = fut[np.arange(n_veh), np.argmax(fut != 0, axis=1)]
    w_h = np.where(lcd[:, 0] == d, lcw[:, 0], 0.0)
    w_end = np.where(lcd[:, -1] == d, lcw[:, -1], 1.0)
    lc_ok = has_lc & (w_end - w_h >= 0.5)
    man = np.zeros(n_veh, np.int64)
    man = np.where(lc_ok & (d > 0), 1, np.where(lc_ok & (d < 0), 2, man))
    man = np.where(turn_ok & (kind == TURN_LEFT), 3, np.where(turn_ok & (kind == TURN_RIGHT), 4, man))
    noisy = pos + measurement_noise(rng, heading)
    return SceneTruth(pos=pos, noisy=noisy, heading=heading, active=active, full=active.all(axis=1), maneuver=man,
                      lc_in_history=lc_ok & (lcd[:, 0] == d), lc_progress=np.where(lc_ok, w_h, 0.0))


def _turn_angle(pts: np.ndarray) -> float:
    d0, d1 = pts[1] - pts[0], pts[-1] - pts[-2]
    return float(wrap_angle(np.arctan2(d1[1], d1[0]) - np.arctan2(d0[1], d0[0])))


def choose_target(road: RoadMap, rec: SimRecord, i: int, truth: SceneTruth, warmup: int,
                  rng: np.random.Generator) -> tuple[int, str, str]:
    """(vehicle index, desired manoeuvre, how it was found: exact | group | any | fallback)."""
    h = warmup + T_HIST - 1
    n = truth.full.shape[0]
    lane = rec.lane[i, :n, h]
    s = rec.s[i, :n, h]
    zlo = np.array([ln.zone_lo for ln in road.lanes] + [1.0])[lane]
    zhi = np.array([ln.zone_hi for ln in road.lanes] + [-1.0])[lane]
    eligible = truth.full & (s >= zlo) & (s <= zhi) & (rec.speed[i, :n, h] > 1.0)
    mix = MIX[road.kind]
    want = str(rng.choice(list(mix), p=list(mix.values())))
    names = np.array(MANEUVERS)[truth.maneuver]
    groups = np.array([GROUP[m] for m in names]) if n else np.zeros(0, str)
    # lane changes well under way at the last observed frame are drawn less often: their future is
    # mostly the end of the manoeuvre (and the label rule, measured from the heading then, sees it
    # as a turn the other way)
    weight = np.where(truth.lc_progress >= 0.1, 0.35, 1.0)
    for how, pool in (("exact", eligible & (names == want)), ("group", eligible & (groups == GROUP[want])),
                      ("any", eligible), ("fallback", truth.full)):
        idx = np.flatnonzero(pool)
        if idx.size:
            return int(rng.choice(idx, p=weight[idx] / weight[idx].sum())), want, how
    raise RuntimeError(f"synthetic scene ({road.kind}): no vehicle is on the map for all "
                       f"{T_HIST + T_FUT} frames; cannot pick a target")


def neighbours(truth: SceneTruth, target: int, max_n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """(N, T_HIST, 2) observed neighbour histories (0 where invalid) and (N, T_HIST) validity."""
    h = T_HIST - 1
    n = truth.full.shape[0]
    pos = truth.pos[:, :T_HIST]
    on_map = truth.active[:, :T_HIST]
    dist = np.hypot(*(pos - truth.pos[target, :T_HIST][None]).transpose(2, 0, 1))
    start = np.where(rng.random(n) < 0.25, rng.integers(1, T_HIST - 2, n), 0)
    gap0 = rng.integers(1, T_HIST - 4, n)
    gap_len = np.where(rng.random(n) < 0.1, rng.integers(2, 6, n), 0)
    t = np.arange(T_HIST)[None, :]
    valid = (on_map & (dist <= SENSOR_RANGE_M) & (t >= start[:, None])
             & ~((t >= gap0[:, None]) & (t < (gap0 + gap_len)[:, None]) & (gap0 + gap_len < h)[:, None]))
    valid[target] = False
    present = np.flatnonzero(valid[:, h] & (dist[:, h] <= NEIGHBOUR_RADIUS_M))
    present = present[np.argsort(dist[present, h], kind="stable")][:max_n]
    gone = np.flatnonzero(valid.any(axis=1) & ~valid[:, h])
    last_seen = np.array([dist[j, np.flatnonzero(valid[j])[-1]] for j in gone]) if gone.size else np.zeros(0)
    gone = gone[np.argsort(last_seen, kind="stable")][:3]  # left the view or the map during the history
    chosen = np.concatenate([present, gone[: max(0, max_n - present.size)]]).astype(np.int64)
    mask = valid[chosen]
    hist = np.where(mask[..., None], truth.noisy[chosen, :T_HIST], 0.0)
    return hist, mask


def make_scenario(scenario_id: str, road: RoadMap, pop: Population, rec: SimRecord, i: int, warmup: int,
                  rng: np.random.Generator, opts: ExtractOptions, dilate: bool = True
                  ) -> tuple[Scenario, SceneTruth, dict]:
    """The scenario of scene ``i`` of a batch record, its truth (for limits and tests) and selection facts.

    With ``dilate=False`` the lane graph holds scale 0 only (see ``lanegraph.dilate_many``)."""
    truth = scene_truth(road, rec, i, len(pop), warmup, rng)
    target, want, how = choose_target(road, rec, i, truth, warmup, rng)
    hist = truth.noisy[target, :T_HIST].copy()
    fut = truth.noisy[target, T_HIST:].copy()
    heading = float(truth.heading[target, T_HIST - 1])
    nbr_hist, nbr_valid = neighbours(truth, target, opts.max_neighbours, rng)
    lanes = crop(map_graph(road, opts.segment_m, hist[-1], opts.radius_m), hist[-1], opts.radius_m, opts.num_scales,
                 dilate)
    man = MANEUVERS[int(truth.maneuver[target])]
    h = warmup + T_HIST - 1
    diag = {
        "maneuver": man, "maneuver_group": GROUP[man], "road": road.kind,
        "driver_headway_s": float(pop.headway_s[target]),
        "speed_mps": float(rec.speed[i, target, h]),
        "lane_change_started_in_history": bool(truth.lc_in_history[target]) if GROUP[man] == "lane_change" else False,
        "in_turn_lane": _in_turn_lane(road, int(rec.lane[i, target, h])),
    }
    if road.kind == "intersection":
        lane_h = road.lanes[int(rec.lane[i, target, h])]
        diag["signal"] = "red" if np.isfinite(lane_h.stop_s) else "green"
    sc = Scenario(scenario_id=scenario_id, dt_s=DT_S, hist_xy_m=hist, fut_xy_m=fut, nbr_hist_xy_m=nbr_hist,
                  nbr_valid=nbr_valid, lanes=lanes, heading_rad=heading,
                  lat_label=lateral_label(hist, fut, heading),
                  headway_s=headway_label(hist, DT_S, nbr_hist[:, -1], nbr_valid[:, -1], heading),
                  diagnostics=diag)
    return sc, truth, {"wanted": want, "found": how}


def _in_turn_lane(road: RoadMap, lane_id: int) -> str:
    """'left' / 'right' if the lane only allows that turn (or is a turn connector), else 'none'."""
    lane = road.lanes[lane_id]
    if lane.turn != TURN_NONE:
        return "left" if lane.turn == TURN_LEFT else "right"
    allowed = [mv for mv in range(3) if lane.next_move[mv] >= 0]
    if len(allowed) == 1 and allowed[0] != 0 and len(set(lane.next_move)) > 1:
        return "left" if allowed[0] == 1 else "right"
    return "none"
