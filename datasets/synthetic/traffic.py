"""Vectorised traffic simulation of many scenes at once (numpy, no Python loop over vehicles).

Longitudinal motion is the Intelligent Driver Model (Treiber, Hennecke, Helbing 2000):
``a = a_max [1 - (v/v0)^4 - (s*/s)^2]``, ``s* = s0 + v T + v dv / (2 sqrt(a_max b))``, with the
IDM evaluated against every constraint on the vehicle's route (the leader on its lane, the
rearmost vehicles on the next two lanes its movement leads to, the leader on a lane it is leaving,
virtual stationary obstacles at red stop lines and lane ends) and the strictest one taken.

Curves and turns are anticipated: the speed allowed now is ``min_q sqrt(v_q^2 + 2 b d_q)`` over
every point q ahead on the route, with curve speeds ``v_q = sqrt(a_lat / kappa_q)`` and planning
deceleration ``b = B_PLAN_REF a_lat / A_LAT_REF`` (a driver who takes curves faster also brakes for
them later; this coupling makes the envelope one precomputed table per lane, scaled per driver),
and the driver tracks it with a proportional controller, so vehicles visibly slow before turns and
curves, smoothly. Positions
between lane points are Catmull-Rom interpolated, so lateral acceleration on tight connectors has
no kinks at the points.

Lane changes follow a quintic lateral profile (zero lateral speed and acceleration at both ends)
over the driver's duration. They start only into free gaps: the new leader and the new follower
must stay above the driver's safe deceleration by IDM (the MOBIL safety criterion, Kesting et al.
2007), and at most one vehicle starts into any 40 m of a lane per step. A vehicle changing lanes
occupies the new lane from the start and the old one until its centre crosses the marking (half
of the lateral shift), so followers in both react to it, and it follows leaders in both meanwhile.

State is flat arrays over all vehicles of all scenes (scene-major, V slots per scene); lanes of all
scenes are packed into one :class:`LaneTable` with global ids, so one sort of all lane occupancies
(:class:`Occupancy`) finds every leader and every gap in O(N log N). The simulation draws no random
numbers: everything random is in the
:class:`~trajrobust.datasets.synthetic.population.Population`, so a scene's result does not
depend on which other scenes share its batch.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from trajrobust.datasets.synthetic.lane_table import LaneTable, quintic
from trajrobust.datasets.synthetic.population import Population
from trajrobust.datasets.synthetic.roads import A_LAT_REF, B_PLAN_REF, RoadMap

DT_S = 0.1
CURVE_GAIN = 2.5  # 1/s: how firmly a driver tracks the speed a curve ahead allows
MAX_DECEL = 8.0  # m/s^2, emergency braking bound
LC_CONFLICT_M = 40.0  # two lane changes may not start into the same lane closer than this
LC_COOLDOWN = 30  # steps between the end of a lane change and the next (10 when the route needs one)


@dataclass
class SimRecord:
    """What the simulation recorded, (S, V, T) per step t = 0..T-1 (state after t steps)."""

    pos: np.ndarray  # (S, V, T, 2) noise-free position
    speed: np.ndarray  # (S, V, T)
    tangent: np.ndarray  # (S, V, T, 2) unit lane tangent
    active: np.ndarray  # (S, V, T) bool: on the map
    lane: np.ndarray  # (S, V, T) scene-local lane id (-1 when inactive)
    s: np.ndarray  # (S, V, T) lane position (reference metres)
    lc_from: np.ndarray  # (S, V, T) scene-local lane being left during a lane change, else -1
    # (the changer occupies it while lc_w < 0.5)
    s_from: np.ndarray  # (S, V, T) position on that lane
    lc_dir: np.ndarray  # (S, V, T) +1 left, -1 right, 0 none
    lc_w: np.ndarray  # (S, V, T) lateral progress 0..1 of the lane change
    fac: np.ndarray  # (S, V, T) metric metres per reference metre at the position


def _idm(v, v_lead, gap, v0, T, a_max, b, s0):
    """IDM acceleration; ``gap`` is the bumper gap (inf = free road)."""
    free = 1.0 - (v / np.maximum(v0, 0.1)) ** 4
    s_star = s0 + np.maximum(0.0, v * T + v * (v - v_lead) / (2 * np.sqrt(a_max * b)))
    inter = np.where(np.isfinite(gap), (s_star / np.maximum(gap, 0.2)) ** 2, 0.0)
    return a_max * (free - inter)


KEY_SPAN, KEY_OFF = 1.0e4, 1.0e3  # sort key = lane * span + (s + off); lanes are shorter than 9 km


@dataclass
class Occupancy:
    """Every vehicle's lane position, and the lane being left by those changing lanes, sorted by
    (global lane, position). Positions are reference metres on each lane."""

    key: np.ndarray  # (M,) sorted keys
    lane: np.ndarray  # (M,) lane of each sorted entry
    s: np.ndarray  # (M,)
    veh: np.ndarray  # (M,) flat vehicle index
    pos_primary: np.ndarray  # (N,) sorted position of each vehicle's own-lane entry (-1: inactive)
    pos_leaving: np.ndarray  # (N,) ... of its entry on the lane it is leaving (-1: none)
    first: np.ndarray  # (NL,) sorted position of each lane's rearmost entry (-1: empty lane)

    @classmethod
    def build(cls, lane, s, lc_from, s_from, active, in_lc, n_lanes: int) -> "Occupancy":
        prim = np.flatnonzero(active)
        sec = np.flatnonzero(active & in_lc)
        e_lane = np.concatenate([lane[prim], lc_from[sec]])
        e_s = np.concatenate([s[prim], s_from[sec]])
        key = e_lane * KEY_SPAN + (e_s + KEY_OFF)
        order = np.argsort(key, kind="stable")
        inv = np.empty_like(order)
        inv[order] = np.arange(order.size)
        pos_p = np.full(lane.size, -1, np.int64)
        pos_s = np.full(lane.size, -1, np.int64)
        pos_p[prim] = inv[:prim.size]
        pos_s[sec] = inv[prim.size:]
        l_sorted = e_lane[order]
        is_first = np.ones(order.size, bool)
        is_first[1:] = l_sorted[1:] != l_sorted[:-1]
        first = np.full(n_lanes, -1, np.int64)
        first[l_sorted[is_first]] = np.flatnonzero(is_first)
        return cls(key=key[order], lane=l_sorted, s=e_s[order], veh=np.concatenate([prim, sec])[order],
                   pos_primary=pos_p, pos_leaving=pos_s, first=first)

    def ahead_of(self, pos: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(distance, vehicle) of the entry after sorted position ``pos`` on the same lane (inf, -1: none)."""
        p = np.where(pos >= 0, pos, 0)
        nxt = np.minimum(p + 1, self.key.size - 1)
        ok = (pos >= 0) & (p + 1 < self.key.size) & (self.lane[nxt] == self.lane[p])
        return np.where(ok, self.s[nxt] - self.s[p], np.inf), np.where(ok, self.veh[nxt], -1)

    def rearmost(self, lanes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(position, vehicle) of the rearmost entry on each of ``lanes`` (inf, -1: empty or lane -1)."""
        f = np.where(lanes >= 0, self.first[np.maximum(lanes, 0)], -1)
        ok = f >= 0
        f0 = np.maximum(f, 0)
        return np.where(ok, self.s[f0], np.inf), np.where(ok, self.veh[f0], -1)

    def around(self, lanes: np.ndarray, s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """For points (lane, s): (distance ahead, vehicle ahead, distance behind, vehicle behind)."""
        p = np.searchsorted(self.key, lanes * KEY_SPAN + (s + KEY_OFF), side="right")
        m = self.key.size
        pa, pb = np.minimum(p, m - 1), np.maximum(p - 1, 0)
        ok_a = (p < m) & (self.lane[pa] == lanes)
        ok_b = (p >= 1) & (self.lane[pb] == lanes)
        return (np.where(ok_a, self.s[pa] - s, np.inf), np.where(ok_a, self.veh[pa], -1),
                np.where(ok_b, s - self.s[pb], np.inf), np.where(ok_b, self.veh[pb], -1))


def _pad(pops: list[Population], name: str, fill, dtype) -> np.ndarray:
    """(S * V,) flat array of a population field, V = the largest population."""
    v = max(len(p) for p in pops)
    out = np.full((len(pops), v), fill, dtype)
    for i, p in enumerate(pops):
        out[i, :len(p)] = getattr(p, name)
    return out.ravel()


PARAMS = ("v0", "headway_s", "a_max", "b_comf", "s0", "length", "a_lat", "lc_dur_s", "b_safe")


def _accept_changes(c, tgt, s_t, fac, occ: Occupancy, v, P, mandatory, incentive, cur_gap, cur_vlead) -> np.ndarray:
    """Which candidate lane changes (flat vehicles ``c``) find a free gap; (C,) bool.

    Free means the new leader and follower gaps stay positive and, by IDM, neither the changer
    behind its new leader nor the new follower behind the changer must brake harder than the
    changer's safe deceleration (MOBIL's safety criterion); a discretionary change also needs an
    incentive (more room and a faster lane). Of candidates heading into the same 40 m of the same
    lane, only the lowest-indexed one starts.
    """
    tg, st, f = tgt[c], s_t[c], fac[c]
    da, ja, db, jb = occ.around(tg, st)
    length = P["length"][c]
    ja0, jb0 = np.maximum(ja, 0), np.maximum(jb, 0)
    gap_a = np.where(ja >= 0, da * f - (length + P["length"][ja0]) / 2, np.inf)
    gap_b = np.where(jb >= 0, db * f - (length + P["length"][jb0]) / 2, np.inf)
    va, vb, vi = v[ja0], v[jb0], v[c]
    b_safe = np.where(mandatory, P["b_safe"][c] + 1.0, P["b_safe"][c])
    acc_self = _idm(vi, va, gap_a, P["v0"][c], P["headway_s"][c], P["a_max"][c], P["b_comf"][c], P["s0"][c])
    acc_foll = _idm(vb, vi, gap_b, P["v0"][jb0], P["headway_s"][jb0], P["a_max"][jb0], P["b_comf"][jb0],
                    P["s0"][jb0])
    ok = (gap_a > 2.0) & (gap_b > 2.0) & (acc_self > -b_safe) & ((jb < 0) | (acc_foll > -b_safe))
    better = (gap_a > cur_gap + 10.0) & ((ja < 0) | (va > cur_vlead + 1.0))
    ok &= mandatory | ~incentive | better
    idx = np.flatnonzero(ok)
    if idx.size > 1:
        same = ((tg[idx, None] == tg[None, idx]) & (np.abs(st[idx, None] - st[None, idx]) < LC_CONFLICT_M)
                & (c[idx][None, :] < c[idx][:, None]))
        ok[idx[same.any(axis=1)]] = False
    return ok


def simulate(roads: list[RoadMap], pops: list[Population], steps: int) -> SimRecord:
    """Run all scenes for ``steps`` steps of DT_S seconds."""
    lt, base = LaneTable.pack(roads)
    S = len(roads)
    P = {k: _pad(pops, k, 0.0, np.float64) for k in PARAMS}
    for k in ("v0", "headway_s", "a_max", "b_comf", "lc_dur_s"):
        P[k] = np.maximum(P[k], 0.1)  # padding slots must not divide by zero
    nveh = np.array([len(p) for p in pops])
    V = int(nveh.max())
    N = S * V
    active = (np.arange(V)[None, :] < nveh[:, None]).ravel()
    lane = np.where(active, _pad(pops, "lane", 0, np.int64) + np.repeat(base, V), -1)
    s = _pad(pops, "s", 0.0, np.float64)
    v = _pad(pops, "v", 0.0, np.float64)
    move = _pad(pops, "move", 0, np.int64)
    plan_dir = _pad(pops, "plan_dir", 0, np.int64)
    plan_t = _pad(pops, "plan_t", 0, np.int64)
    lc_from = np.full(N, -1, np.int64)
    lc_dir = np.zeros(N, np.int64)
    lc_t0 = np.zeros(N, np.int64)
    lc_end = np.full(N, -10 ** 6, np.int64)
    idx_all = np.arange(N)
    a_lat_scale = np.sqrt(P["a_lat"] / A_LAT_REF)
    n_lanes = len(lt.npts)

    rec = {k: np.zeros((steps, N), dt) for k, dt in (("speed", float), ("active", bool), ("lane", np.int64),
                                                     ("s", float), ("lc_from", np.int64), ("s_from", float),
                                                     ("lc_dir", np.int64), ("lc_w", float), ("fac", float))}
    rec_pos = np.zeros((steps, N, 2))
    rec_tan = np.zeros((steps, N, 2))

    for t in range(steps):
        in_lc = lc_from >= 0
        lane0, from0 = np.maximum(lane, 0), np.maximum(lc_from, 0)
        s_from = np.where(in_lc, s + lt.off[lane0] - lt.off[from0], 0.0)
        near = lt.nearest(lane0, s)
        w = np.where(in_lc, quintic((t - lc_t0) * DT_S / P["lc_dur_s"]), 1.0)
        # metric metres per reference metre along the actual path: during a lane change it blends
        # the two lanes' (exact for parallel offsets, where fac = 1 - kappa d is linear in d)
        fac_i = np.where(in_lc, w * lt.fac[near] + (1 - w) * lt.fac[lt.nearest(from0, s_from)], lt.fac[near])
        # ---- record the state after t steps
        pos = lt.point(lane0, s)
        lc_idx = np.flatnonzero(in_lc)
        if lc_idx.size:  # lateral offset towards the lane being left, fading out along the profile
            p_from = lt.point(from0[lc_idx], s_from[lc_idx])
            pos[lc_idx] += (1.0 - w[lc_idx])[:, None] * (p_from - pos[lc_idx])
        rec_pos[t] = pos
        rec_tan[t] = lt.tan[near]
        rec["speed"][t] = v
        rec["active"][t] = active
        rec["lane"][t] = np.where(active, lt.local[lane0], -1)
        rec["s"][t] = s
        rec["lc_from"][t] = np.where(active & in_lc, lt.local[from0], -1)
        rec["s_from"][t] = s_from
        rec["lc_dir"][t] = np.where(active & in_lc, lc_dir, 0)
        rec["lc_w"][t] = np.where(in_lc, w, 0.0)
        rec["fac"][t] = fac_i
        if t == steps - 1:
            break

        # ---- route: the current lane and the two lanes the movement leads to
        r0 = lane0
        # a driver still needing a lane change for its movement looks ahead along the lane's default
        r1 = np.where(active, lt.next_move[r0, move], -1)
        r1 = np.where(active & (r1 < 0), lt.next_move[r0, lt.default_move[r0]], r1)
        r2 = np.where(r1 >= 0, lt.next_move[np.maximum(r1, 0), move], -1)
        len0 = lt.length[r0]
        len1 = np.where(r1 >= 0, lt.length[np.maximum(r1, 0)], np.inf)
        # ---- leader: nearest occupancy ahead on the route (and on the lane being left)
        # a changer occupies the lane it leaves until its centre crosses the marking (half way)
        occ = Occupancy.build(lane, s, lc_from, s_from, active, in_lc & (w < 0.5), n_lanes)
        g0, j0 = occ.ahead_of(occ.pos_primary)
        g3, j3 = occ.ahead_of(occ.pos_leaving)
        f1, j1 = occ.rearmost(r1)
        f2, j2 = occ.rearmost(r2)
        # IDM against every constraint: the leader on the lane, the rearmost vehicles on the next two
        # lanes of the route, the leader on the lane being left, and the nearest virtual stop on the
        # route; the strictest one binds (one nearest obstacle alone would hide a slow one behind)
        stop = np.full(N, np.inf)
        for r, o in ((r0, -s), (r1, len0 - s), (r2, len0 + len1 - s)):
            st = np.where(r >= 0, lt.stop_s[np.maximum(r, 0)] + o, np.inf)
            stop = np.minimum(stop, np.where(st > -0.5, st, np.inf))
        gaps = np.stack([g0, len0 - s + f1, len0 + len1 - s + f2, g3, stop])  # (5, N) reference metres
        who = np.stack([j0, j1, j2, j3, np.full(N, -1)])
        is_veh = who >= 0
        who0 = np.maximum(who, 0)
        bumpers = np.where(is_veh, gaps * fac_i - (P["length"] + P["length"][who0]) / 2,
                           gaps * fac_i - P["length"] / 2)
        bumpers[:4] = np.where(is_veh[:4], bumpers[:4], np.inf)
        v_obst = np.where(is_veh, v[who0], 0.0)
        accs = _idm(v, v_obst, bumpers, P["v0"], P["headway_s"], P["a_max"], P["b_comf"], P["s0"])
        bind = np.argmin(accs, axis=0)
        acc = accs[bind, idx_all]
        bumper = bumpers[bind, idx_all]
        v_lead = v_obst[bind, idx_all]
        use_stop = (bind == 4) & np.isfinite(stop)
        has_lead = is_veh[bind, idx_all]
        # ---- curve and turn anticipation along the route (the envelope of the lane, and of the
        # next two lanes from their starts, less the distance to them)
        env = lt.env[near]
        for r, d_ref in ((r1, len0 - s), (r2, len0 + len1 - s)):
            env = np.minimum(env, np.where(r >= 0, lt.env[lt.start[np.maximum(r, 0)]] + 2 * B_PLAN_REF * d_ref * fac_i,
                                           np.inf))
        v_allow = a_lat_scale * np.sqrt(np.maximum(env, 0.0))
        acc = np.minimum(acc, np.maximum(CURVE_GAIN * (v_allow - v), -5.0))
        acc = np.clip(acc, -MAX_DECEL, P["a_max"])

        # ---- lane changes: required by the route, planned, or to pass a slow leader
        need = np.where(active, lt.need[r0, move], 0)
        reroute = (need != 0) & (s > lt.lc_hi[r0]) & (lt.next_move[r0, lt.default_move[r0]] >= 0)
        move = np.where(reroute, lt.default_move[r0], move)
        need = np.where(reroute, 0, need)
        planned = np.where((plan_dir != 0) & (t >= plan_t), plan_dir, 0)
        slow_lead = (~use_stop & has_lead & (bumper < 2 * v + 25) & (v_lead < P["v0"] - 3)
                     & (v < P["v0"] - 2) & ((t + idx_all) % 10 == 0))
        disc = np.where(slow_lead, np.where(lt.left[r0] >= 0, 1, -1), 0)
        want = np.where(need != 0, need, np.where(planned != 0, planned, disc))
        cand = active & ~in_lc & (want != 0) & (t - lc_end >= np.where(need != 0, 10, LC_COOLDOWN))
        tgt = np.where(want > 0, lt.left[r0], lt.right[r0])
        tgt0 = np.maximum(tgt, 0)
        s_t = s + lt.off[r0] - lt.off[tgt0]
        has_next = lt.next_move[tgt0, move] >= 0
        cand &= (tgt >= 0) & lt.lc_target_ok[tgt0]
        cand &= (s_t >= lt.lc_lo[tgt0]) & (s_t <= lt.lc_hi[tgt0]) & (s >= lt.lc_lo[r0]) & (s <= lt.lc_hi[r0])
        cand &= ~has_next | (s_t + v * P["lc_dur_s"] / fac_i <= lt.length[tgt0] - 5.0)  # done before it ends
        cand &= (need != 0) | (lt.need[tgt0, move] == 0)
        # a plan that cannot be carried out from this lane is dropped, not retried forever
        plan_dir = np.where((planned != 0) & (need == 0) & ((tgt < 0) | ~lt.lc_target_ok[tgt0]), 0, plan_dir)
        c = np.flatnonzero(cand)
        if c.size:
            ok = _accept_changes(c, tgt, s_t, fac_i, occ, v, P, need[c] != 0, (need[c] == 0) & (planned[c] == 0),
                                 bumper[c], v_lead[c])
            c = c[ok]
        if c.size:
            lc_from[c] = lane[c]
            lc_dir[c] = want[c]
            lc_t0[c] = t
            lane[c] = tgt[c]
            s[c] = s_t[c]
            plan_dir[c] = 0
            # fac_i stays: the path is still the lane being left

        # ---- integrate (ballistic; a stopping vehicle stops exactly)
        v_new = v + acc * DT_S
        dist = np.where(v_new < 0, v ** 2 / np.maximum(-2 * acc, 1e-9), v * DT_S + 0.5 * acc * DT_S ** 2)
        v = np.where(active, np.maximum(v_new, 0.0), 0.0)
        s = s + np.where(active, dist, 0.0) / fac_i
        lane0 = np.maximum(lane, 0)
        over = active & (s >= lt.length[lane0])
        nxt = lt.next_move[lane0, move]
        go = over & (nxt >= 0)
        s = np.where(go, s - lt.length[lane0], s)
        lc_from = np.where(go, -1, lc_from)  # changes complete before a lane ends; never straddle
        lane = np.where(go, nxt, lane)
        active = active & ~(over & (nxt < 0))
        done = (lc_from >= 0) & ((t + 1 - lc_t0) * DT_S >= P["lc_dur_s"])
        lc_end = np.where(done, t + 1, lc_end)
        lc_from = np.where(done, -1, lc_from)
        lc_dir = np.where(lc_from >= 0, lc_dir, 0)

    def out(a: np.ndarray) -> np.ndarray:  # (steps, N, ...) -> (S, V, steps, ...)
        return np.moveaxis(a.reshape(steps, S, V, *a.shape[2:]), 0, 2)

    return SimRecord(pos=out(rec_pos), tangent=out(rec_tan), **{k: out(a) for k, a in rec.items()})
