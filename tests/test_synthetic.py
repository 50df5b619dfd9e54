"""The embedded synthetic dataset: lane graph, labels, physics, determinism, caching, free gaps."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from trajrobust.api import DatasetOptions
from trajrobust.datasets.cache import load_split
from trajrobust.datasets.limits import motion_profile
from trajrobust.datasets.scenario import LAT_FORWARD, LAT_LEFT, LAT_RIGHT, dilate_edges, pack_scenarios
from trajrobust.datasets.synthetic import SyntheticDataset
from trajrobust.datasets.synthetic import generator
from trajrobust.datasets.synthetic.diagnose import ade, cv_forecast, lane_follow_forecast
from trajrobust.registry import DATASETS

torch.set_num_threads(1)

SIZES = {"train": 32, "val": 16, "test": 256}


@pytest.fixture(scope="module")
def built():
    return SyntheticDataset().build("test", DatasetOptions(seed=3, sizes=SIZES))


def _edge_set(e: np.ndarray) -> set[tuple[int, int]]:
    return set(map(tuple, e.T.tolist()))


def test_registered_with_protocol():
    cls = DATASETS.get("synthetic")
    assert cls is SyntheticDataset
    assert (cls.dt_s, cls.t_hist, cls.t_fut, cls.splits) == (0.1, 20, 30, ("train", "val", "test"))
    with pytest.raises(ValueError, match="unknown split"):
        SyntheticDataset().build("dev", DatasetOptions(sizes={"dev": 2}))


def test_scenarios_have_the_protocol_shapes_and_unique_ids(built):
    assert len(built) == 256 and built.has_map and built.dt_s == 0.1
    assert [s.scenario_id for s in built.scenarios] == [f"synthetic-test-{i}" for i in range(256)]
    for s in built.scenarios:
        s.validate()
        assert s.hist_xy_m.shape == (20, 2) and s.fut_xy_m.shape == (30, 2) and s.has_future
        assert s.nbr_valid[:, -1].sum() >= 1 or s.nbr_valid.shape[0] == 0
        # invalid neighbour frames are zeros, valid ones real positions near the target
        assert np.all(s.nbr_hist_xy_m[~s.nbr_valid] == 0.0)
        near = np.hypot(*(s.nbr_hist_xy_m[s.nbr_valid] - s.hist_xy_m[-1]).T)
        assert near.size == 0 or near.max() < 120.0
        assert s.nbr_valid.shape[0] <= 16


def test_lane_graph_links_are_consistent(built):
    for s in built.scenarios[:64]:
        g = s.lanes
        assert g.num_scales == 6 and g.num_nodes > 50
        # predecessor and successor are exact inverses at scale 0 (and at every dilation)
        for k in range(g.num_scales):
            assert _edge_set(g.pre[k]) == _edge_set(g.suc[k][::-1]), (s.scenario_id, k)
        # the successor's centreline continues the segment: end meets start, direction similar
        u, v = g.suc[0]
        end_u = g.ctrs_m[u] + g.vecs_m[u] / 2
        start_v = g.ctrs_m[v] - g.vecs_m[v] / 2
        gap = np.hypot(*(end_u - start_v).T)
        assert np.mean(gap < 0.05) > 0.98, s.scenario_id
        assert gap.max() < 3.5, s.scenario_id  # a merge joins mid-segment
        cos = (g.vecs_m[u] * g.vecs_m[v]).sum(1) / (np.hypot(*g.vecs_m[u].T) * np.hypot(*g.vecs_m[v].T))
        assert cos.min() > np.cos(np.radians(45)), s.scenario_id
        # left and right mirror each other; a left neighbour lies to the left, one lane over
        assert _edge_set(g.left) == _edge_set(g.right[::-1])
        if g.left.shape[1]:
            a, b = g.left
            rel = g.ctrs_m[b] - g.ctrs_m[a]
            cross = g.vecs_m[a, 0] * rel[:, 1] - g.vecs_m[a, 1] * rel[:, 0]
            assert np.all(cross > 0), s.scenario_id
            assert np.all((np.hypot(*rel.T) > 2.0) & (np.hypot(*rel.T) < 6.5)), s.scenario_id
        # dilations are the boolean powers A^(2^k)
        ref = dilate_edges(g.suc[0], g.num_nodes, 6)
        assert all(np.array_equal(a_, b_) for a_, b_ in zip(ref, g.suc))
        assert g.turn.sum(1).max() <= 1.0


def test_lane_graph_has_turns_intersections_and_control(built):
    by_road = {}
    for s in built.scenarios:
        by_road.setdefault(s.diagnostics["road"], []).append(s.lanes)
    assert set(by_road) == {"straight", "curve", "intersection", "merge"}
    for g in by_road["intersection"]:
        assert g.turn[:, 0].any() and g.turn[:, 1].any() and g.intersect.any() and g.control.any()
        # turn lanes are inside the intersection
        assert np.all(g.intersect[g.turn.sum(1) > 0] == 1.0)
    for g in by_road["straight"] + by_road["curve"]:
        assert not g.turn.any() and not g.intersect.any()


def test_num_scales_option():
    b = SyntheticDataset().build("val", DatasetOptions(seed=0, sizes={"train": 8, "val": 4},
                                                       extra={"num_scales": 3}))
    assert all(s.lanes.num_scales == 3 for s in b.scenarios)


def test_every_lateral_class_is_common(built):
    lab = np.array([s.lat_label for s in built.scenarios])
    labelled = lab[lab >= 0]
    assert labelled.size > 0.8 * lab.size
    for cls in (LAT_FORWARD, LAT_LEFT, LAT_RIGHT):
        assert np.mean(labelled == cls) >= 0.10, cls


def test_headway_labels_are_common_and_follow_the_drivers(built):
    hw = np.array([s.headway_s for s in built.scenarios])
    has = np.isfinite(hw)
    assert has.mean() >= 0.25
    assert np.all((hw[has] > 0) & (hw[has] <= 10.0))
    driver = np.array([s.diagnostics["driver_headway_s"] for s in built.scenarios])
    assert np.all((driver >= 0.5) & (driver <= 3.5))
    # the label measures what the IDM driver keeps: rank correlation with its parameter
    from scipy.stats import spearmanr

    assert spearmanr(hw[has], driver[has]).statistic > 0.2


def test_manoeuvre_groups_are_common_and_agree_with_labels(built):
    diag = [s.diagnostics for s in built.scenarios]
    groups = np.array([d["maneuver_group"] for d in diag])
    assert set(groups) == {"straight", "lane_change", "turn"}
    for g in ("straight", "lane_change", "turn"):
        assert np.mean(groups == g) >= 0.15, g
    lab = np.array([s.lat_label for s in built.scenarios])
    man = np.array([d["maneuver"] for d in diag])
    road = np.array([d["road"] for d in diag])
    for m, want in (("turn_left", LAT_LEFT), ("turn_right", LAT_RIGHT)):
        sel = (man == m) & (lab >= 0)
        assert sel.sum() >= 10 and np.mean(lab[sel] == want) > 0.8, m
    # lane changes on straight roads (curves add their own heading change to the label rule)
    sel = np.isin(man, ["lane_change_left", "lane_change_right"]) & (road == "straight") & (lab >= 0)
    want = np.where(man[sel] == "lane_change_left", LAT_LEFT, LAT_RIGHT)
    assert sel.sum() >= 10 and np.mean(lab[sel] == want) > 0.7


def test_intent_is_partly_observable(built):
    diag = [s.diagnostics for s in built.scenarios]
    lc = [d for d in diag if d["maneuver_group"] == "lane_change"]
    assert np.mean([d["lane_change_started_in_history"] for d in lc]) > 0.3
    turns = [s for s in built.scenarios if s.diagnostics["maneuver_group"] == "turn"]

    def speed(h, i):
        return np.hypot(*(h[i] - h[i - 5])) / 0.5

    # drivers slow before turning, and most turn from a lane that only allows that turn
    assert np.mean([speed(s.hist_xy_m, 19) < speed(s.hist_xy_m, 5) for s in turns]) > 0.7
    assert np.mean([s.diagnostics["in_turn_lane"] != "none" for s in turns]) > 0.5


def test_neighbour_tracks_are_partial(built):
    valid = np.concatenate([s.nbr_valid for s in built.scenarios])
    assert np.mean(~valid[:, 0] & valid[:, -1]) > 0.1  # entering the view during the history
    assert np.mean(valid[:, 0] & ~valid[:, -1]) > 0.0  # left the view before its end


def test_physics_is_plausible(built):
    tracks = np.stack([np.concatenate([s.hist_xy_m, s.fut_xy_m]) for s in built.scenarios])
    # the motion itself (an 11-frame moving average removes the 10 cm along-track tracker jitter,
    # docs/NOISE.md) is gentle
    kernel = np.ones(11) / 11
    smooth = np.stack([np.stack([np.convolve(t[:, k], kernel, mode="valid") for k in range(2)], -1) for t in tracks])
    prof = motion_profile(smooth, 0.1)
    assert prof["speed"].max() < 35.0
    acc = np.hypot(prof["lon_acc"], prof["lat_acc"])
    assert np.percentile(acc, 99) < 8.0 and np.mean(acc > 8.0) < 0.005
    # the limits come from the noisy tracks, like real data's: finite differences of tracker
    # jitter dominate acceleration and jerk maxima (Argoverse's are larger still)
    lim = built.limits
    assert 10.0 < lim.speed < 40.0 and 15.0 < lim.lon_acc < 150.0 and 300.0 < lim.lon_jerk < 5000.0
    assert "train" in lim.source


def test_map_matters_more_than_constant_velocity(built):
    sc = built.scenarios[:160]
    cv = np.mean([ade(cv_forecast(s.hist_xy_m, s.t_fut, s.dt_s), s.fut_xy_m) for s in sc])
    lane = np.mean([ade(lane_follow_forecast(s), s.fut_xy_m) for s in sc])
    assert 1.2 < cv < 3.5
    assert lane < 0.7 * cv


def _arrays(scenarios) -> dict[str, np.ndarray]:
    return pack_scenarios(scenarios)


def _same(a: dict, b: dict, atol: float = 0.0) -> bool:
    def eq(x: np.ndarray, y: np.ndarray) -> bool:
        if x.dtype.kind == "f" and y.dtype.kind == "f":
            if atol:
                return x.shape == y.shape and np.allclose(x, y, atol=atol, rtol=0, equal_nan=True)
            return np.array_equal(x, y, equal_nan=True)  # no headway label = NaN
        if x.dtype.kind == "U" and atol:
            return x.shape == y.shape  # diagnostics JSON carries floats too
        return np.array_equal(x, y)

    return a.keys() == b.keys() and all(eq(a[k], b[k]) for k in a)


def test_deterministic_per_seed_and_split():
    ds = SyntheticDataset()
    opts = DatasetOptions(seed=11, sizes={"train": 8, "val": 12, "test": 12})
    a = ds.build("val", opts)
    b = ds.build("val", opts)
    assert _same(_arrays(a.scenarios), _arrays(b.scenarios)) and a.limits == b.limits
    # another split or seed: other scenes
    c = ds.build("test", opts)
    assert not np.allclose(np.stack([s.hist_xy_m for s in a.scenarios]), np.stack([s.hist_xy_m for s in c.scenarios]))
    d = ds.build("val", DatasetOptions(seed=12, sizes={"train": 8, "val": 12}))
    assert not np.allclose(np.stack([s.hist_xy_m for s in a.scenarios]), np.stack([s.hist_xy_m for s in d.scenarios]))
    # (a smaller split is not an exact prefix of a larger one: the simulation is vectorised over
    # batches of scenes, float rounding differs with the batch, and car following amplifies it)


def test_every_split_carries_the_train_limits():
    from trajrobust.datasets.synthetic import dataset as ds_module

    ds = SyntheticDataset()
    opts = DatasetOptions(seed=5, sizes={"train": 20, "val": 6, "test": 6})
    train = ds.build("train", opts)
    ds_module._LIMITS.clear()  # val/test regenerate the train scenes' tracks instead of reusing them
    assert ds.build("val", opts).limits == train.limits == ds.build("test", opts).limits
    pct = DatasetOptions(seed=5, sizes={"train": 20, "val": 6}, limits_percentile=90.0)
    assert ds.build("val", pct).limits.speed < train.limits.speed
    assert ds.build("val", DatasetOptions(seed=5, sizes={"train": 20, "val": 6}, limits_percentile=None)
                    ).limits.speed > train.limits.speed  # the maximum


def test_cache_round_trip(tmp_path):
    opts = DatasetOptions(seed=2, cache_dir=tmp_path, sizes={"train": 8, "val": 4, "test": 10})
    first = load_split("synthetic", "test", opts)
    files = sorted(p.name for p in (tmp_path / "datasets" / "synthetic").iterdir())
    assert len(files) == 2 and files[0].endswith(".json") and files[1].endswith(".npz")
    again = load_split("synthetic", "test", opts)
    assert _same(_arrays(first.scenarios), _arrays(again.scenarios))
    assert again.limits == first.limits and again.report == first.report
    fresh = SyntheticDataset().build("test", opts)
    assert _same(_arrays(fresh.scenarios), _arrays(again.scenarios))
    assert [s.diagnostics for s in again.scenarios] == [s.diagnostics for s in fresh.scenarios]


def test_lane_changes_take_free_gaps():
    starts, closest = 0, np.inf
    for _, _, _, pops, rec in generator.simulate_scenes(7, "train", range(48)):
        S, V, T = rec.lane.shape
        for k in range(S):
            n = len(pops[k])
            starts += int(((rec.lc_dir[k, :n, 1:] != 0) & (rec.lc_dir[k, :n, :-1] == 0)).sum())
            # occupancy: every vehicle's lane, and the lane it is leaving until half way across
            leaving = np.where(rec.lc_w[k, :n] < 0.5, rec.lc_from[k, :n], -1)
            lane = np.concatenate([rec.lane[k, :n], leaving])  # (2n, T)
            s = np.concatenate([rec.s[k, :n], rec.s_from[k, :n]])
            fac = np.concatenate([rec.fac[k, :n], rec.fac[k, :n]])
            owner = np.concatenate([np.arange(n), np.arange(n)])
            for t in range(T):
                ok = lane[:, t] >= 0
                la, sa, fa, ow = lane[ok, t], s[ok, t], fac[ok, t], owner[ok]
                same = (la[:, None] == la[None, :]) & (ow[:, None] != ow[None, :])
                if same.any():
                    d = np.abs(sa[:, None] - sa[None, :]) * fa[:, None]
                    closest = min(closest, float(d[same].min()))
    assert starts > 30  # the check means something only if lanes are changed
    assert closest > 4.0


def test_tracker_noise_matches_its_calibration_targets():
    """The noisy tracks' median |jerk| against the real-track targets in scenes.py (docs/NOISE.md):
    ApolloScape's at 2 Hz (every 5th frame; the calibration target) and the Argoverse 1 sample's
    tracked vehicles at 10 Hz (one scenario: a looser check). The old isotropic 5 cm jitter fails
    the 2 Hz longitudinal check (0.52x); millimetre jitter fails every one."""
    from trajrobust.datasets.synthetic import scenes

    tracks = np.stack(generator.track_sample(0, "train", 64))
    assert len(tracks) > 1000
    for sub, dt, target, factor in ((5, 0.5, scenes.NOISE_TARGET_2HZ, 1.2), (1, 0.1, scenes.NOISE_TARGET_10HZ, 1.5)):
        prof = motion_profile(tracks[:, ::sub], dt)
        for k, want in target.items():
            got = float(np.median(prof[k]))
            assert want / factor < got < want * factor, (k, dt, got, want)
