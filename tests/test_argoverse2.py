"""Argoverse 2 adapter: values against the raw parquet rows and map JSON written by the fixtures."""

from __future__ import annotations

import json
import os
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).parent))
import fixtures_real as fx  # noqa: E402

from trajrobust.api import DatasetOptions  # noqa: E402
from trajrobust.datasets import argoverse2 as a2  # noqa: E402
from trajrobust.datasets import argoverse2_map as a2map  # noqa: E402
from trajrobust.datasets.cache import load_split  # noqa: E402
from trajrobust.datasets.lanegraph import TIE_M2, _side_edges, build_lane_graph, midline, midlines  # noqa: E402
from trajrobust.datasets.raw import DatasetFormatError
from trajrobust.datasets.scenario import dilate_edges  # noqa: E402

SMALL = dict(num_tracks=16, num_roads=2, segments=3, points=(6, 9))


def opts(root: Path, tmp: Path, **kw) -> DatasetOptions:
    return DatasetOptions(root=root, cache_dir=tmp / "cache", **kw)


def lane_nodes(lanes: list[fx.Lane]) -> dict[int, np.ndarray]:
    """Lane id -> its node indices, in map (JSON) order, as the adapter numbers them."""
    out, k = {}, 0
    for ln in lanes:
        n = len(ln.centerline) - 1
        out[ln.lane_id] = np.arange(k, k + n)
        k += n
    return out


def has_edge(edges: np.ndarray, u: int, v: int) -> bool:
    return bool(np.any((edges[0] == u) & (edges[1] == v)))


def test_history_future_neighbours_equal_raw_rows(tmp_path):
    root = tmp_path / "av2"
    scs = fx.write_av2_root(root, "train", 3, seed=3, **SMALL)
    s = load_split("argoverse2", "train", opts(root, tmp_path))
    assert len(s) == 3 and s.t_hist == 20 and s.t_fut == 30 and s.dt_s == pytest.approx(0.1)
    by_id = {sc.scenario_id: sc for sc in s.scenarios}
    for raw in scs:
        sc = by_id[raw.scenario_id]
        focal = raw.tracks[raw.focal]
        np.testing.assert_array_equal(sc.hist_xy_m, focal["xy"][30:50])
        np.testing.assert_array_equal(sc.fut_xy_m, focal["xy"][50:80])
        assert sc.heading_rad == focal["heading"][49]
        want = [tid for tid, tr in raw.tracks.items() if tid != raw.focal and 49 in tr["steps"]
                and tr["type"] in a2.DYNAMIC_TYPES]
        assert sorted(sc.diagnostics["nbr_track_ids"]) == sorted(want)
        for i, tid in enumerate(sc.diagnostics["nbr_track_ids"]):
            tr = raw.tracks[tid]
            for j, step in enumerate(range(30, 50)):
                hit = np.nonzero(tr["steps"] == step)[0]
                assert sc.nbr_valid[i, j] == bool(hit.size)
                if hit.size:
                    np.testing.assert_array_equal(sc.nbr_hist_xy_m[i, j], tr["xy"][hit[0]])
        assert sc.lat_label in (-1, 0, 1, 2)


def test_lane_graph_centerline_midline_links(tmp_path):
    rng = np.random.default_rng(5)
    sc = fx.write_av2_scenario(tmp_path / "av2" / "train", rng, centerline=set(), **SMALL)  # lanes listed below
    with_cl = {ln.lane_id for ln in sc.lanes[::2]}
    fx.write_av2_map(sc.map_json, sc.lanes, centerline=with_cl)
    graph, info = a2map.read_map(sc.map_json, num_scales=3)
    assert info == {"lanes": len(sc.lanes), "lanes_with_centerline": len(with_cl)}
    nodes = lane_nodes(sc.lanes)
    assert graph.num_nodes == sum(len(v) for v in nodes.values()) and graph.num_scales == 3
    graph.validate()
    for ln in sc.lanes:
        idx = nodes[ln.lane_id]
        want = 0.5 * (ln.centerline[1:] + ln.centerline[:-1])
        if ln.lane_id in with_cl:  # the centerline as written
            np.testing.assert_array_equal(graph.ctrs_m[idx], want)
        else:  # midline of the boundaries: on these roads it is the centreline, up to rounding
            np.testing.assert_allclose(graph.ctrs_m[idx], want, atol=1e-6)
    # a known lane: road 0, middle lane, segment 0 -> successor segment 1, left neighbour = lane 0
    lid = 1_000_000 + 100
    a, b, left = nodes[lid], nodes[lid + 1], nodes[lid - 100]
    assert has_edge(graph.suc[0], a[-1], b[0]) and has_edge(graph.pre[0], b[0], a[-1])
    assert has_edge(graph.suc[0], a[0], a[1]) and not has_edge(graph.suc[0], a[-1], nodes[lid + 100][0])
    assert has_edge(graph.suc[1], a[-1], b[1])  # dilation: two segments along
    assert np.isin(graph.left[0][np.isin(graph.left[0], a)], a).all()
    lefts = graph.left[1][np.isin(graph.left[0], a)]
    assert lefts.size == a.size and np.isin(lefts, left).all()
    rights = graph.right[1][np.isin(graph.right[0], left)]
    assert np.isin(rights, a).all() and rights.size == left.size
    # dangling links (to lanes outside the local map) are dropped, not errors
    last = nodes[1_000_000 + 100 + SMALL["segments"] - 1]
    assert not np.isin(graph.suc[0][0], last[-1]).any()
    assert graph.turn.sum() == 0 and graph.control.sum() == 0


def test_pre_from_transpose_equals_direct_dilation():
    rng = np.random.default_rng(0)
    lanes = fx.make_lanes(rng, fx.random_roads(rng, 2, (0.0, 0.0)), segments=4, points=(4, 7), dangling=False)
    ids = np.array([ln.lane_id for ln in lanes])
    idx = {lid: i for i, lid in enumerate(ids)}
    suc = np.array([(idx[ln.lane_id], idx[s]) for ln in lanes for s in ln.successors]).T
    pre = np.array([(idx[ln.lane_id], idx[p]) for ln in lanes for p in ln.predecessors]).T
    none = np.zeros((2, 0), np.int64)
    g = build_lane_graph([ln.centerline for ln in lanes], pre, suc, none, none, np.zeros((len(lanes), 2)),
                         np.zeros(len(lanes)), np.zeros(len(lanes)), num_scales=4)
    # the same one-step relation, dilated directly
    count = np.array([len(ln.centerline) - 1 for ln in lanes])
    first = np.cumsum(count) - count
    n = int(count.sum())
    pre0 = [(u + 1, u) for i in range(len(lanes)) for u in range(first[i], first[i] + count[i] - 1)]
    pre0 += [(first[i], first[j] + count[j] - 1) for i, j in pre.T]
    direct = dilate_edges(np.array(pre0).T, n, 4)
    for k in range(4):
        np.testing.assert_array_equal(g.pre[k], direct[k])
    # inconsistent predecessor lists are dilated on their own
    g2 = build_lane_graph([ln.centerline for ln in lanes], pre[:, :1], suc, none, none, np.zeros((len(lanes), 2)),
                          np.zeros(len(lanes)), np.zeros(len(lanes)), num_scales=2)
    assert g2.pre[0].shape[1] == g.pre[0].shape[1] - (pre.shape[1] - 1)


def test_side_edges_match_brute_force():
    rng = np.random.default_rng(1)
    lanes = fx.make_lanes(rng, fx.random_roads(rng, 2, (0.0, 0.0)), segments=2, points=(5, 12))
    count = np.array([len(ln.centerline) - 1 for ln in lanes])
    first = np.cumsum(count) - count
    pts = [ln.centerline for ln in lanes]
    ctrs = np.concatenate([0.5 * (p[1:] + p[:-1]) for p in pts])
    vecs = np.concatenate([p[1:] - p[:-1] for p in pts])
    idx = {ln.lane_id: i for i, ln in enumerate(lanes)}
    pairs = np.array([(idx[ln.lane_id], idx[ln.left_neighbor]) for ln in lanes if ln.left_neighbor]).T
    got = _side_edges(ctrs, vecs, first, count, pairs)
    want = []
    for i, j in pairs.T:
        for u in range(first[i], first[i] + count[i]):
            cand = np.arange(first[j], first[j] + count[j])
            d2 = ((ctrs[cand] - ctrs[u]) ** 2).sum(axis=1)
            v = int(cand[np.nonzero(d2 <= d2.min() + TIE_M2)[0][0]])  # ties: the first along lane j
            d = np.sqrt(d2)
            ang = abs((np.arctan2(*vecs[u][::-1]) - np.arctan2(*vecs[v][::-1]) + np.pi) % (2 * np.pi) - np.pi)
            if d.min() < 6.0 and ang < np.pi / 4:
                want.append((u, v))
    assert got.shape[1] == len(want) > 0
    assert sorted(map(tuple, got.T.tolist())) == sorted(want)


def test_side_edge_ties_do_not_hang_on_rounding():
    # node 0 of lane 0 is exactly as near to nodes 2 and 3 of lane 1 (x = -1 and +1); nudging the
    # coordinates by rounding-size amounts must not change which one is chosen (the first)
    ctrs = np.array([[0.0, 0.0], [5.0, 0.0], [-1.0, 3.0], [1.0, 3.0]]) + 3000.0
    vecs = np.tile([[1.0, 0.0]], (4, 1))
    first, count, pairs = np.array([0, 2]), np.array([2, 2]), np.array([[0], [1]])
    base = _side_edges(ctrs, vecs, first, count, pairs)
    assert base[:, 0].tolist() == [0, 2]
    rng = np.random.default_rng(0)
    for _ in range(20):
        nudged = ctrs + rng.uniform(-2e-12, 2e-12, ctrs.shape)  # a few ulps at 3000 m
        assert (_side_edges(nudged, vecs, first, count, pairs) == base).all()


def test_vectorised_midlines_equal_one_at_a_time():
    rng = np.random.default_rng(3)
    left = [np.cumsum(rng.normal(size=(int(c), 2)), axis=0) + 3000.0 for c in rng.integers(2, 25, 40)]
    right = [np.cumsum(rng.normal(size=(int(c), 2)), axis=0) + 1500.0 for c in rng.integers(2, 25, 40)]
    left[0] = np.repeat(left[0][:1], len(left[0]), axis=0)  # a zero-length boundary
    interleaved = [p for pair in zip(left, right) for p in pair]
    got, n = midlines(np.concatenate(interleaved), [len(p) for p in interleaved])
    want = [midline(a, b) for a, b in zip(left, right)]
    assert n.tolist() == [len(w) for w in want]
    np.testing.assert_allclose(got, np.concatenate(want), rtol=0, atol=1e-9)


def test_turn_from_curvature_and_intersection(tmp_path):
    rng = np.random.default_rng(2)
    road = fx.Road((0.0, 0.0), 0.0, 1 / 15.0)  # a tight left turn: 90 degrees over 23.6 m
    lanes = fx.make_lanes(rng, [road], lanes_per_road=1, segments=1, seg_len_m=np.pi / 2 * 15, points=(12, 12))
    lanes += fx.make_lanes(rng, [fx.Road((0.0, 50.0), 0.0, -1 / 15.0)], lanes_per_road=1, segments=1,
                           seg_len_m=np.pi / 2 * 15, points=(12, 12), id_base=2_000_000)
    lanes += fx.make_lanes(rng, [fx.Road((0.0, 90.0), 0.0, 0.0)], lanes_per_road=1, segments=1, id_base=3_000_000)
    lanes[2].is_intersection = True
    path = tmp_path / "map.json"
    fx.write_av2_map(path, lanes)
    g, _ = a2map.read_map(path, 1)
    per_lane = np.repeat(np.arange(3), [len(ln.centerline) - 1 for ln in lanes])
    np.testing.assert_array_equal(g.turn[per_lane == 0], [[1, 0]] * 11)
    np.testing.assert_array_equal(g.turn[per_lane == 1], [[0, 1]] * 11)
    assert g.turn[per_lane == 2].sum() == 0
    np.testing.assert_array_equal(g.intersect, (per_lane == 2).astype(float))


def test_real_size_scenario_and_export(tmp_path):
    """A scenario the size of a real one: ~60 tracks x 110 steps, 150 lane segments."""
    from trajrobust.cli.data import export_split

    root = tmp_path / "av2"
    (raw,) = fx.write_av2_root(root, "val", 1, seed=11)
    assert len(raw.lanes) == 150 and len(raw.tracks) == 60
    out = tmp_path / "x.npz"
    with pytest.warns(UserWarning, match="no 'train' split"):
        info = export_split("argoverse2", root, "val", opts(root, tmp_path), out)
    assert info["scenarios"] == 1
    with np.load(out, allow_pickle=False) as z:
        assert list(z["scenario_id"]) == [raw.scenario_id]
        np.testing.assert_array_equal(z["hist"][0], raw.tracks[raw.focal]["xy"][30:50])
        np.testing.assert_array_equal(z["fut"][0], raw.tracks[raw.focal]["xy"][50:80])
        assert z["dt"] == pytest.approx(0.1) and z["lat_label"].dtype == np.int64
    s = load_split("argoverse2", "val", opts(root, tmp_path))
    assert s.scenarios[0].lanes.num_scales == 6 and s.has_map
    assert s.scenarios[0].lanes.num_nodes == sum(len(ln.centerline) - 1 for ln in raw.lanes)


def test_test_split_has_no_future_nor_labels(tmp_path):
    root = tmp_path / "av2"
    fx.write_av2_root(root, "test", 2, seed=4, num_steps=50, **SMALL)
    with pytest.warns(UserWarning, match="no 'train' split; physical limits come from split 'test'"):
        s = load_split("argoverse2", "test", opts(root, tmp_path))
    assert len(s) == 2 and s.report["has_future"] is False
    for sc in s.scenarios:
        assert np.isnan(sc.fut_xy_m).all() and sc.fut_xy_m.shape == (30, 2) and not sc.has_future
        assert sc.lat_label == -1 and np.isnan(sc.headway_s)


def test_limits_from_train_split_for_val(tmp_path):
    root = tmp_path / "av2"
    fx.write_av2_root(root, "train", 2, seed=6, **SMALL)
    fx.write_av2_root(root, "val", 1, seed=7, **SMALL)
    o = opts(root, tmp_path)
    train = load_split("argoverse2", "train", o)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no "no training split" warning
        val = load_split("argoverse2", "val", o)
    assert val.limits == train.limits and "train" in val.limits.source
    # limits = the percentile rule over the scored/focal vehicle tracks of train, at 0.1 s
    from trajrobust.datasets.limits import DEFAULT_PERCENTILE, limits_from_tracks
    tracks = []
    for p in a2.Argoverse2().split_files(root, "train"):
        tracks += a2._limit_tracks(a2.read_tracks(p))[0]
    assert train.limits.as_dict() == limits_from_tracks(tracks, [0.1] * len(tracks),
                                                        percentile=DEFAULT_PERCENTILE).as_dict()
    mx = load_split("argoverse2", "val", opts(root, tmp_path, limits_percentile=None)).limits
    assert mx.as_dict() == limits_from_tracks(tracks, [0.1] * len(tracks)).as_dict()
    o99 = opts(root, tmp_path, limits_percentile=50.0)
    assert load_split("argoverse2", "val", o99).limits.speed < train.limits.speed


@pytest.mark.parametrize("kind, problem", [
    ("missing_column", "missing column 'heading'"),
    ("wrong_type", "column 'position_x' has type string"),
    ("nan", "column position_y is nan"),
    ("inf", "column position_y is inf"),
    ("duplicate", "duplicate (timestep"),
    ("no_target", "no target: focal track 'no-such-track'"),
    ("huge_num_timestamps", "num_timestamps 2000000000 is implausible"),
    ("jump", "m in 0.1 s from row"),
])
def test_malformed_parquet_names_file_row_problem(tmp_path, kind, problem):
    root = tmp_path / "av2"
    (sc,) = fx.write_av2_root(root, "train", 1, seed=8, **SMALL)
    row = fx.av2_corrupt(sc, kind)
    with pytest.raises(DatasetFormatError) as ei:
        load_split("argoverse2", "train", opts(root, tmp_path))
    msg = str(ei.value)
    assert sc.parquet.name in msg and problem in msg
    if row is not None:
        assert f"row {row}:" in msg and ei.value.row == row


def test_float_timestamps_are_accepted(tmp_path):
    root = tmp_path / "av2"
    (sc,) = fx.write_av2_root(root, "train", 1, seed=9, **SMALL)
    fx.av2_corrupt(sc, "float_timestamps")
    assert len(load_split("argoverse2", "train", opts(root, tmp_path))) == 1


def test_bad_map_json_and_missing_files(tmp_path):
    root = tmp_path / "av2"
    a, b, c = fx.write_av2_root(root, "train", 3, seed=10, **SMALL)
    a.map_json.write_text('{"lane_segments": {\n "1": {"id": 1,, }}}')
    b.parquet.unlink()
    os.unlink(c.map_json)
    for sc, problem in ((a, "not valid JSON"), (b, "scenario folder has no scenario parquet"),
                        (c, "map file is missing")):
        with pytest.raises(DatasetFormatError) as ei:
            a2.parse_checked(sc.parquet, a2.Context(root, True, True, 2))
        assert problem in str(ei.value) and sc.scenario_id in str(ei.value)
    with pytest.raises(DatasetFormatError) as ei:
        a2map.read_map(a.map_json, 2)
    assert ei.value.row == 2  # the JSON error's line


@pytest.mark.parametrize("centerline, edit, problem", [
    ("none", lambda seg: seg["left_lane_boundary"][1].update(x="east"), "left_lane_boundary: Expected `float`"),
    ("none", lambda seg: seg["right_lane_boundary"].__delitem__(slice(1, None)), "right_lane_boundary has 1 point"),
    ("all", lambda seg: seg.pop("successors"), "missing required field `successors`"),
    ("all", lambda seg: seg.update(predecessors="none"), "Expected `array`, got `str`"),
    ("all", lambda seg: seg["centerline"][0].pop("y"), "missing required field `y`"),
])
def test_bad_lane_segment_names_map_lane_and_problem(tmp_path, centerline, edit, problem):
    root = tmp_path / "av2"
    (sc,) = fx.write_av2_root(root, "train", 1, seed=11, centerline=centerline, **SMALL)
    doc = json.loads(sc.map_json.read_text())
    lane_id, seg = sorted(doc["lane_segments"].items())[2]
    edit(seg)
    sc.map_json.write_text(json.dumps(doc))
    with pytest.raises(DatasetFormatError) as ei:
        a2map.read_map(sc.map_json, 2)
    msg = str(ei.value)
    assert sc.map_json.name in msg and f"lane segment {lane_id}" in msg and problem in msg, msg


def test_skip_lists_malformed_and_counts_unusable(tmp_path, capsys):
    root = tmp_path / "av2"
    scs = fx.write_av2_root(root, "train", 4, seed=12, **SMALL)
    fx.av2_corrupt(scs[0], "nan")
    fx.av2_corrupt(scs[1], "no_target")
    rng = np.random.default_rng(1)
    fx.write_av2_scenario(root / "train", rng, focal_type="pedestrian", **SMALL)
    s = load_split("argoverse2", "train", opts(root, tmp_path, on_error="skip"))
    assert len(s) == 2
    skipped = {Path(x["file"]).name: x for x in s.report["skipped_files"]}
    assert set(skipped) == {scs[0].parquet.name, scs[1].parquet.name}
    assert skipped[scs[0].parquet.name]["kind"] == "NaN or inf" and skipped[scs[1].parquet.name]["kind"] == "no target"
    assert s.report["unusable"] == {"target not a vehicle (pedestrian)": 1}
    err = capsys.readouterr().err
    assert "skipped 2 malformed file(s)" in err and scs[0].parquet.name in err and "target not a vehicle" in err


def test_cache_reload_and_rebuild_on_change(tmp_path, monkeypatch):
    root = tmp_path / "av2"
    (sc,) = fx.write_av2_root(root, "train", 1, seed=13, **SMALL)
    o = opts(root, tmp_path)
    first = load_split("argoverse2", "train", o)
    calls = []
    orig = a2.Argoverse2.build
    monkeypatch.setattr(a2.Argoverse2, "build", lambda self, *a, **k: calls.append(1) or orig(self, *a, **k))
    again = load_split("argoverse2", "train", o)
    assert not calls and again.cache_key == first.cache_key
    np.testing.assert_array_equal(again.scenarios[0].hist_xy_m, first.scenarios[0].hist_xy_m)
    np.testing.assert_array_equal(again.scenarios[0].lanes.suc[5], first.scenarios[0].lanes.suc[5])
    # modify the raw file: shift the focal track by 1 m
    tr = sc.tracks[sc.focal]
    tr["xy"] = tr["xy"] + 1.0
    fx.write_av2_parquet(sc.parquet, sc.scenario_id, sc.tracks, sc.focal)
    st = sc.parquet.stat()
    os.utime(sc.parquet, ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))
    rebuilt = load_split("argoverse2", "train", o)
    assert calls and rebuilt.cache_key != first.cache_key
    np.testing.assert_array_equal(rebuilt.scenarios[0].hist_xy_m, first.scenarios[0].hist_xy_m + 1.0)
    # touching the map file alone does not rebuild (the key reads contents); changing its bytes does
    calls.clear()
    os.utime(sc.map_json, ns=(st.st_atime_ns, st.st_mtime_ns + 2 * 10**9))
    load_split("argoverse2", "train", o)
    assert not calls
    sc.map_json.write_text(sc.map_json.read_text() + "\n")
    load_split("argoverse2", "train", o)
    assert calls


def test_parallel_parse_identical_and_ordered(tmp_path, monkeypatch):
    from trajrobust.datasets import raw

    root = tmp_path / "av2"
    fx.write_av2_root(root, "train", 6, seed=14, **SMALL)
    serial = a2.Argoverse2().build("train", opts(root, tmp_path / "s"))
    monkeypatch.setattr(raw, "PARALLEL_MIN_FILES", 2)
    monkeypatch.setenv(raw.WORKERS_ENV, "2")
    par = a2.Argoverse2().build("train", opts(root, tmp_path / "p"))
    assert par.report["workers"] == 2 and serial.report["workers"] == 1
    assert [s.scenario_id for s in par.scenarios] == [s.scenario_id for s in serial.scenarios]
    files = [s.diagnostics["file"] for s in serial.scenarios]
    assert files == sorted(files)
    for x, y in zip(serial.scenarios, par.scenarios):
        np.testing.assert_array_equal(x.hist_xy_m, y.hist_xy_m)
        np.testing.assert_array_equal(x.nbr_hist_xy_m, y.nbr_hist_xy_m)
        np.testing.assert_array_equal(x.lanes.left, y.lanes.left)
        for k in range(6):  # int32 in transit, int64 again on arrival
            assert y.lanes.suc[k].dtype == y.lanes.pre[k].dtype == np.int64
            np.testing.assert_array_equal(x.lanes.pre[k], y.lanes.pre[k])
        assert y.lanes.turn.dtype == y.lanes.control.dtype == y.lanes.intersect.dtype == np.float64
        assert y.lanes.right.dtype == y.lanes.left.dtype == np.int64
        np.testing.assert_array_equal(x.lanes.turn, y.lanes.turn)
        np.testing.assert_array_equal(x.lanes.intersect, y.lanes.intersect)
    assert par.limits == serial.limits


def test_a_map_without_lanes_is_an_error_not_a_map(tmp_path):
    root = tmp_path / "av2"
    (sc,) = fx.write_av2_root(root, "train", 1, seed=12, **SMALL)
    sc.map_json.write_text('{"lane_segments": {}, "drivable_areas": {}, "pedestrian_crossings": {}}')
    with pytest.raises(DatasetFormatError, match="the map has no lane segments"):
        a2map.read_map(sc.map_json, 2)


def test_a_scenario_folder_without_its_parquet_is_skipped_and_reported_under_skip(tmp_path):
    root = tmp_path / "av2"
    scs = fx.write_av2_root(root, "train", 3, seed=4, **SMALL)
    scs[0].parquet.unlink()
    s = load_split("argoverse2", "train", opts(root, tmp_path, on_error="skip"))
    assert len({sc.scenario_id for sc in s.scenarios}) >= 1
    assert "scenario folder has no scenario parquet" in str(s.report)
    with pytest.raises(DatasetFormatError, match="scenario folder has no scenario parquet"):
        load_split("argoverse2", "train", opts(root, tmp_path / "raise"))

