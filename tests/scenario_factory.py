"""Small hand-built scenarios for unit tests (a straight lane along the heading)."""

from __future__ import annotations

import numpy as np

from trajrobust.datasets.scenario import LaneGraph, Scenario, dilate_edges


def straight_scenario(i: int = 0, *, lanes: bool = True, n_nbr: int = 3, speed: float | None = None,
                      heading: float | None = None, t_hist: int = 20, t_fut: int = 30, dt: float = 0.1,
                      origin=(1000.0, -500.0)) -> Scenario:
    rng = np.random.default_rng(i)
    v = rng.uniform(5, 15) if speed is None else speed
    h = rng.uniform(-3, 3) if heading is None else heading
    t = np.arange(t_hist + t_fut) * dt
    # gentle curvature so the history is not degenerate for the jerk limits
    curve = 0.02 * rng.normal() * (v * t) ** 2 / 20.0
    local = np.stack([v * t, curve], -1)
    rot = np.array([[np.cos(h), -np.sin(h)], [np.sin(h), np.cos(h)]])
    xy = local @ rot.T + np.asarray(origin)
    nbr = xy[None, :t_hist] + rng.normal(0, 8, (n_nbr, 1, 2)) @ rot.T  # offsets in the local frame
    valid = np.ones((n_nbr, t_hist), bool)
    if n_nbr:
        valid[0, :5] = False  # a partial track
        nbr[0, :5] = 0.0
    g = None
    if lanes:
        L = 40
        s = np.linspace(-40, 80, L)
        ctr = np.stack([s, np.zeros(L)], -1) @ rot.T + xy[t_hist - 1]
        vec = np.tile(np.array([s[1] - s[0], 0.0]) @ rot.T, (L, 1))
        suc0 = np.stack([np.arange(L - 1), np.arange(1, L)])
        g = LaneGraph(ctr, vec, np.zeros((L, 2)), np.zeros(L), np.zeros(L), dilate_edges(suc0[::-1].copy(), L, 4),
                      dilate_edges(suc0, L, 4), np.zeros((2, 0), np.int64), np.zeros((2, 0), np.int64))
    return Scenario(f"test-{i}", dt, xy[:t_hist], xy[t_hist:], nbr, valid, g, lat_label=0, headway_s=2.0,
                    diagnostics={"maneuver_group": "straight"})
