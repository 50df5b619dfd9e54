"""Diagnostics of the synthetic world: how hard it is, and how often the label rules agree with it.

Run ``python -m trajrobust.datasets.synthetic.diagnose [--split test] [--n 300] [--seed 0]``. It
prints the generation time, manoeuvre / road / label shares, physical plausibility, and the ADE
over the 3 s horizon of two baselines, overall and per manoeuvre group:

- ``cv``: constant velocity from the mean velocity over the last 0.5 s
  (:func:`trajrobust.metrics.constant_velocity`, the lead's baseline);
- ``lane``: a map-aware baseline that needs no training: it follows the lane graph from the node
  under the target, at the constant-velocity speed, keeping its lateral offset from the
  centreline; at branches it takes the path that ends nearest the true end point (an oracle for
  the route only). Its ratio to ``cv`` shows how much the map is worth.
- ``lane_straight``: the same, but at branches it takes the straightest path (no oracle): what
  following the map is worth without inferring intent.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from trajrobust.datasets.labels import lateral_label
from trajrobust.datasets.limits import motion_profile
from trajrobust.datasets.scenario import LAT_NAMES, LaneGraph, Scenario, cv_forecast, frame_heading  # noqa: F401 (re-exported)


def _paths(g: LaneGraph, start: int, length_m: float, max_paths: int = 32) -> list[list[int]]:
    """Node sequences from ``start`` along successor edges covering ``length_m`` (or dead ends)."""
    succ: dict[int, list[int]] = {}
    for u, v in g.suc[0].T:
        succ.setdefault(int(u), []).append(int(v))
    seg = np.hypot(g.vecs_m[:, 0], g.vecs_m[:, 1])
    out, stack = [], [([start], float(seg[start]))]
    while stack and len(out) < max_paths:
        path, dist = stack.pop()
        nxt = succ.get(path[-1], [])
        if dist >= length_m or not nxt:
            out.append(path)
            continue
        for v in nxt:
            if v not in path:
                stack.append((path + [v], dist + float(seg[v])))
    return out or [[start]]


def lane_follow_forecast(sc: Scenario, oracle_branch: bool = True) -> np.ndarray:
    """Follow the lane under the target at the constant-velocity speed (see the module docstring).

    At branches: the path ending nearest the true end point (``oracle_branch``), else the one whose
    end heading is closest to the current heading."""
    g, hist, dt, tf = sc.lanes, sc.hist_xy_m, sc.dt_s, sc.t_fut
    cv = cv_forecast(hist, tf, dt)
    if g is None or g.num_nodes == 0:
        return cv
    p = hist[-1]
    h = frame_heading(hist, sc.heading_rad)
    u = np.array([np.cos(h), np.sin(h)])
    seg = np.hypot(g.vecs_m[:, 0], g.vecs_m[:, 1])
    cosang = (g.vecs_m @ u) / np.maximum(seg, 1e-9)
    dist = np.hypot(*(g.ctrs_m - p).T)
    cost = np.where(cosang > 0.7, dist + 4.0 * (1 - cosang), np.inf)
    if not np.isfinite(cost).any():
        return cv
    start = int(np.argmin(cost))
    speed = float(np.hypot(*(cv[0] - hist[-1]))) / dt
    travel = speed * dt * np.arange(1, tf + 1)
    best, best_err = cv, np.inf
    for path in _paths(g, start, travel[-1] + 5.0):
        a = g.ctrs_m[path] - g.vecs_m[path] / 2
        poly = np.concatenate([a, (g.ctrs_m[path[-1]] + g.vecs_m[path[-1]] / 2)[None]])
        cum = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(poly, axis=0).T))])
        # project p on the first segment; keep its signed lateral offset
        d0 = poly[1] - poly[0]
        l0 = max(float(np.hypot(*d0)), 1e-9)
        s0 = float(np.clip((p - poly[0]) @ d0 / l0, 0.0, l0))
        nrm0 = np.array([-d0[1], d0[0]]) / l0
        off = float((p - poly[0]) @ nrm0)
        at = np.clip(s0 + travel, 0.0, cum[-1])
        k = np.clip(np.searchsorted(cum, at, side="right") - 1, 0, len(poly) - 2)
        frac = (at - cum[k]) / np.maximum(cum[k + 1] - cum[k], 1e-9)
        d = poly[k + 1] - poly[k]
        pts = poly[k] + frac[:, None] * d
        nrm = np.stack([-d[:, 1], d[:, 0]], 1) / np.maximum(np.hypot(d[:, 0], d[:, 1]), 1e-9)[:, None]
        pts = pts + off * nrm
        # beyond the mapped lanes, continue straight at the same speed
        over = s0 + travel - cum[-1]
        if (over > 0).any():
            tail = d[-1] / max(float(np.hypot(*d[-1])), 1e-9)
            pts = pts + np.maximum(over, 0.0)[:, None] * tail
        if oracle_branch:
            err = float(np.hypot(*(pts[-1] - sc.fut_xy_m[-1])))
        else:
            end = g.vecs_m[path[-1]]
            err = -float(end @ u) / max(float(np.hypot(*end)), 1e-9)
        if err < best_err:
            best, best_err = pts, err
    return best


def ade(pred: np.ndarray, fut: np.ndarray) -> float:
    return float(np.hypot(*(pred - fut).T).mean())


def summarise(scenarios: list[Scenario]) -> dict:
    """Shares, physics and baseline ADEs of a list of scenarios (see the module docstring)."""
    groups = np.array([s.diagnostics["maneuver_group"] for s in scenarios])
    mans = np.array([s.diagnostics["maneuver"] for s in scenarios])
    labels = np.array([s.lat_label for s in scenarios])
    cv = np.array([ade(cv_forecast(s.hist_xy_m, s.t_fut, s.dt_s), s.fut_xy_m) for s in scenarios])
    lane = np.array([ade(lane_follow_forecast(s), s.fut_xy_m) for s in scenarios])
    straight = np.array([ade(lane_follow_forecast(s, oracle_branch=False), s.fut_xy_m) for s in scenarios])
    tracks = np.stack([np.concatenate([s.hist_xy_m, s.fut_xy_m]) for s in scenarios])
    prof = motion_profile(tracks, scenarios[0].dt_s)
    acc = np.hypot(prof["lon_acc"], prof["lat_acc"])
    labelled = labels >= 0
    out = {
        "n": len(scenarios),
        "maneuver": {m: float(np.mean(mans == m)) for m in sorted(set(mans))},
        "road": {r: float(np.mean([s.diagnostics["road"] == r for s in scenarios]))
                 for r in sorted({s.diagnostics["road"] for s in scenarios})},
        "labelled": float(labelled.mean()),
        "lateral_share_of_labelled": {LAT_NAMES[k]: float(np.mean(labels[labelled] == k)) for k in (0, 1, 2)},
        "headway_labelled": float(np.mean([np.isfinite(s.headway_s) for s in scenarios])),
        "label_agrees": {m: float(np.mean(labels[mans == m] == {"turn_left": 1, "lane_change_left": 1,
                                                               "turn_right": 2, "lane_change_right": 2,
                                                               "straight": 0}[m]))
                         for m in sorted(set(mans))},
        "speed_max": float(prof["speed"].max()), "speed_p99": float(np.percentile(prof["speed"], 99)),
        "acc_p99": float(np.percentile(acc, 99)), "acc_share_over_8": float(np.mean(acc > 8.0)),
        "ade_cv": float(cv.mean()), "ade_lane": float(lane.mean()), "ade_lane_straight": float(straight.mean()),
        "ratio_lane_cv": float(lane.mean() / cv.mean()), "ratio_lane_straight_cv": float(straight.mean() / cv.mean()),
        "by_group": {gname: {"share": float(np.mean(groups == gname)), "ade_cv": float(cv[groups == gname].mean()),
                             "ade_lane": float(lane[groups == gname].mean()),
                             "ade_lane_straight": float(straight[groups == gname].mean())}
                     for gname in sorted(set(groups))},
        "nodes_mean": float(np.mean([s.lanes.num_nodes for s in scenarios])),
        "neighbours_mean": float(np.mean([s.nbr_valid.shape[0] for s in scenarios])),
    }
    return out


def main(argv: list[str] | None = None) -> None:
    from trajrobust.api import DatasetOptions
    from trajrobust.datasets.synthetic.dataset import SyntheticDataset

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--split", default="test", choices=SyntheticDataset.splits)
    ap.add_argument("--n", type=int, default=300)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    t0, c0 = time.time(), time.process_time()
    built = SyntheticDataset().build(args.split, DatasetOptions(seed=args.seed, sizes={args.split: args.n}))
    wall, cpu = time.time() - t0, time.process_time() - c0
    print(f"built {len(built)} {args.split} scenarios in {wall:.1f} s wall / {cpu:.1f} s CPU "
          f"(including the train limits); target choice {built.report['target_choice']}")
    print(f"limits: {built.limits}")
    summary = summarise(built.scenarios)
    for key, val in summary.items():
        if isinstance(val, dict):
            print(f"{key}:")
            for k, v in val.items():
                print(f"  {k}: " + (", ".join(f"{a}={b:.3f}" for a, b in v.items()) if isinstance(v, dict)
                                    else f"{v:.3f}"))
        else:
            print(f"{key}: {val:.3f}" if isinstance(val, float) else f"{key}: {val}")
    # the same lateral rule on the constant-velocity forecast: CV can only ever say "forward"
    cv_lab = [lateral_label(s.hist_xy_m, cv_forecast(s.hist_xy_m, s.t_fut, s.dt_s), s.heading_rad)
              for s in built.scenarios]
    print(f"lateral label of the CV forecast equals the true label: "
          f"{np.mean([a == s.lat_label for a, s in zip(cv_lab, built.scenarios)]):.3f}")


if __name__ == "__main__":
    main()
