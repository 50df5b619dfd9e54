"""Argoverse 1 adapter: the real sample (scenario 34586) and fixture CSVs and vector maps."""

from __future__ import annotations

import csv
import os
import shutil
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).parent))
import fixtures_real as fx  # noqa: E402

from trajrobust.api import DatasetOptions  # noqa: E402
from trajrobust.datasets import argoverse1 as a1  # noqa: E402
from trajrobust.datasets import argoverse1_map as a1map  # noqa: E402
from trajrobust.datasets.cache import load_split  # noqa: E402
from trajrobust.datasets.raw import DatasetFormatError

SAMPLE = Path("/work/shared/samples/argoverse1_34586.csv")
if not SAMPLE.exists():  # the samples folder beside the repository
    SAMPLE = Path(__file__).resolve().parents[2] / "shared" / "samples" / "argoverse1_34586.csv"


def opts(root: Path, tmp: Path, **kw) -> DatasetOptions:
    return DatasetOptions(root=root, cache_dir=tmp / "cache", **kw)


def sample_root(tmp: Path) -> Path:
    root = tmp / "av1"
    dst = root / "forecasting_sample" / "data" / "34586.csv"
    dst.parent.mkdir(parents=True)
    shutil.copyfile(SAMPLE, dst)
    assert dst.read_bytes() == SAMPLE.read_bytes()
    return root


def raw_rows(path: Path) -> tuple[np.ndarray, dict[str, dict[float, tuple[float, float]]], dict[str, str]]:
    """Independent reading with the csv module: sorted unique timestamps, per-track positions."""
    ts, tracks, types = set(), {}, {}
    with open(path, newline="") as f:
        for row in csv.DictReader(f):
            t = float(row["TIMESTAMP"])
            ts.add(t)
            tracks.setdefault(row["TRACK_ID"], {})[t] = (float(row["X"]), float(row["Y"]))
            types[row["TRACK_ID"]] = row["OBJECT_TYPE"]
    return np.array(sorted(ts)), tracks, types


def test_real_sample_history_future_neighbours(tmp_path):
    root = sample_root(tmp_path)
    with pytest.warns(UserWarning) as rec:
        s = load_split("argoverse1", "forecasting_sample", opts(root, tmp_path))
    msgs = [str(w.message) for w in rec]
    assert sum("map-free" in m for m in msgs) == 1  # said once
    assert any("no 'train' split; physical limits come from split 'forecasting_sample'" in m for m in msgs)
    assert len(s) == 1 and not s.has_map
    sc = s.scenarios[0]
    ts, tracks, types = raw_rows(SAMPLE)
    assert len(ts) == 50 and len(tracks) == 40
    agent = next(k for k, v in types.items() if v == "AGENT")
    assert sc.scenario_id == "34586" and sc.diagnostics["target_track"] == agent and sc.lanes is None
    np.testing.assert_array_equal(sc.hist_xy_m, [tracks[agent][t] for t in ts[:20]])
    np.testing.assert_array_equal(sc.fut_xy_m, [tracks[agent][t] for t in ts[20:50]])
    assert sc.dt_s == (ts[49] - ts[0]) / 49 and np.isnan(sc.heading_rad)
    want = sorted(k for k, v in tracks.items() if k != agent and ts[19] in v)
    assert sorted(sc.diagnostics["nbr_track_ids"]) == want
    for i, tid in enumerate(sc.diagnostics["nbr_track_ids"]):
        for j, t in enumerate(ts[:20]):
            assert sc.nbr_valid[i, j] == (t in tracks[tid])
            if t in tracks[tid]:
                np.testing.assert_array_equal(sc.nbr_hist_xy_m[i, j], tracks[tid][t])
    assert sc.nbr_valid[:, -1].all() and sc.lat_label in (-1, 0, 1, 2)


def test_real_sample_export(tmp_path):
    from trajrobust.cli.data import export_split, inspect_split

    root = sample_root(tmp_path)
    out = tmp_path / "e.npz"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        export_split("argoverse1", root, None, opts(root, tmp_path), out)  # default split: the one present
        info = inspect_split("argoverse1", root, None, opts(root, tmp_path))
    ts, tracks, types = raw_rows(SAMPLE)
    agent = next(k for k, v in types.items() if v == "AGENT")
    with np.load(out, allow_pickle=False) as z:
        assert z["scenario_id"].tolist() == ["34586"] and z["hist"].shape == (1, 20, 2)
        np.testing.assert_array_equal(z["hist"][0], [tracks[agent][t] for t in ts[:20]])
        np.testing.assert_array_equal(z["fut"][0], [tracks[agent][t] for t in ts[20:]])
        assert float(z["dt"]) == pytest.approx((ts[49] - ts[0]) / 49)
    assert info["split"] == "forecasting_sample" and info["scenarios"] == 1 and info["has_map"] is False
    assert sum(info["lateral"].values()) == 1


def test_real_sample_with_vector_map(tmp_path):
    root = sample_root(tmp_path)
    ts, tracks, types = raw_rows(SAMPLE)
    agent = next(k for k, v in types.items() if v == "AGENT")
    last = np.array(tracks[agent][ts[19]])
    rng = np.random.default_rng(0)
    near = fx.Road((last[0] - 30.0, last[1] - 10.0), 0.6, 0.002)
    far = fx.Road((last[0] + 600.0, last[1]), 1.0, 0.0)
    lanes = fx.av1_map_lanes(rng, tuple(last), roads=[near, far], segments=4)
    fx.write_av1_map(root / "map_files" / fx.AV1_MAP_NAMES["PIT"], lanes)
    o = opts(root, tmp_path, extra={"num_scales": 3})
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the "no train split" warning
        s = load_split("argoverse1", "forecasting_sample", o)
    g = s.scenarios[0].lanes
    assert s.has_map and g is not None and g.num_scales == 3
    g.validate()
    crop = [ln for ln in lanes if np.linalg.norm(ln.centerline - last, axis=1).min() <= 80.0]
    assert 0 < len(crop) < len(lanes) and all(ln.road == 0 for ln in crop)
    nodes, k = {}, 0
    for ln in crop:
        nodes[ln.lane_id] = np.arange(k, k + 9)  # 10 nd points, 9 segments
        k += 9
    assert g.num_nodes == k
    for ln in crop:
        idx = nodes[ln.lane_id]
        np.testing.assert_array_equal(g.ctrs_m[idx], 0.5 * (ln.centerline[1:] + ln.centerline[:-1]))
        np.testing.assert_array_equal(g.turn[idx], [[ln.turn_direction == "LEFT", ln.turn_direction == "RIGHT"]] * 9)
        assert (g.control[idx] == float(ln.has_traffic_control)).all()
        assert (g.intersect[idx] == float(ln.is_intersection)).all()
        for sid in ln.successors:
            if sid in nodes:  # successor tag -> edge from this lane's last to the next lane's first segment
                assert np.any((g.suc[0][0] == idx[-1]) & (g.suc[0][1] == nodes[sid][0]))
                assert np.any((g.pre[0][0] == nodes[sid][0]) & (g.pre[0][1] == idx[-1]))
        if ln.left_neighbor in nodes:  # l_neighbor_id -> left edges into that lane
            v = g.left[1][np.isin(g.left[0], idx)]
            assert v.size == 9 and np.isin(v, nodes[ln.left_neighbor]).all()
        else:
            assert not np.isin(g.left[0], idx).any()
    assert g.turn[:, 0].sum() > 0 and g.control.sum() > 0 and g.intersect.sum() > 0


def write_fixture(path: Path, seed: int, **kw) -> fx.Av1Scenario:
    return fx.write_av1_scenario(path, np.random.default_rng(seed), **kw)


@pytest.mark.filterwarnings("ignore:argoverse1. no vector map")
def test_frame_index_is_timestamp_rank_and_gaps_are_masked(tmp_path):
    root = tmp_path / "av1"
    raw = write_fixture(root / "train" / "data" / "1001.csv", 1, num_others=10)
    s = load_split("argoverse1", "train", opts(root, tmp_path))
    sc = s.scenarios[0]
    steps = np.diff(raw.timestamps)
    assert steps.min() < 0.095 and steps.max() > 0.125  # irregular, as the real data
    ag = raw.tracks[raw.agent]
    np.testing.assert_array_equal(sc.hist_xy_m, ag["xy"][:20])
    np.testing.assert_array_equal(sc.fut_xy_m, ag["xy"][20:50])
    for i, tid in enumerate(sc.diagnostics["nbr_track_ids"]):
        tr = raw.tracks[tid]
        np.testing.assert_array_equal(sc.nbr_valid[i], np.isin(np.arange(20), tr["frames"]))
    want = [k for k, v in raw.tracks.items() if k != raw.agent and 19 in v["frames"]]
    assert sorted(sc.diagnostics["nbr_track_ids"]) == sorted(want)
    assert sc.dt_s == pytest.approx((raw.timestamps[-1] - raw.timestamps[0]) / 49, abs=1e-12)


@pytest.mark.filterwarnings("ignore:argoverse1. no vector map")
def test_limits_from_train_resampled_and_test_obs(tmp_path):
    root = tmp_path / "av1"
    for i in range(2):
        write_fixture(root / "train" / "data" / f"{10 + i}.csv", 10 + i)
    write_fixture(root / "val" / "data" / "20.csv", 20)
    write_fixture(root / "test_obs" / "data" / "30.csv", 30, num_frames=20)
    o = opts(root, tmp_path)
    with pytest.warns(UserWarning, match="map-free"):
        train = load_split("argoverse1", "train", o)
    # constant-speed vehicles at irregular time steps: resampling in time keeps the speed exact
    assert train.limits.speed == pytest.approx(9.0, rel=1e-3)
    with warnings.catch_warnings(record=True) as rec:
        warnings.simplefilter("always")
        val = load_split("argoverse1", "val", o)
        test = load_split("argoverse1", "test_obs", o)
    assert not any("no 'train' split" in str(w.message) for w in rec)
    assert val.limits == train.limits == test.limits
    sc = test.scenarios[0]
    assert not sc.has_future and np.isnan(sc.fut_xy_m).all() and sc.lat_label == -1 and np.isnan(sc.headway_s)
    assert test.report["has_future"] is False
    # a train/val file that stops at 20 frames is counted as unusable, not dropped silently
    write_fixture(root / "val" / "data" / "21.csv", 21, num_frames=20)
    val2 = load_split("argoverse1", "val", o)
    assert len(val2) == 1 and val2.report["unusable"] == {"fewer than 50 timestamps (no complete future)": 1}


@pytest.mark.parametrize("kind, problem", [
    ("missing_column", "missing column 'Y'"),
    ("unparsable", "column X: unparsable number '12.3.4'"),
    ("wrong_type", "column TIMESTAMP: unparsable number '2019-05-01T12:00:00'"),
    ("nan", "column X has a missing value ('NaN')"),
    ("inf", "column X is inf"),
    ("duplicate", "duplicate (TIMESTAMP"),
    ("no_target", "no target: no AGENT row"),
    ("bad_type_value", "OBJECT_TYPE 'CAR' is not one of AV, AGENT, OTHERS"),
    ("huge_coordinate", "position (1e+300, "),
])
def test_malformed_csv_names_file_line_problem(tmp_path, kind, problem):
    root = tmp_path / "av1"
    path = root / "train" / "data" / "77.csv"
    write_fixture(path, 3)
    line = fx.av1_corrupt(path, kind)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        with pytest.raises(DatasetFormatError) as ei:
            load_split("argoverse1", "train", opts(root, tmp_path))
    msg = str(ei.value)
    assert "77.csv" in msg and problem in msg, msg
    if line is not None:
        assert f"line {line}:" in msg and ei.value.row == line


def test_skip_mode_lists_skipped_files(tmp_path, capsys):
    root = tmp_path / "av1"
    for i in range(4):
        write_fixture(root / "train" / "data" / f"{i}.csv", i)
    fx.av1_corrupt(root / "train" / "data" / "1.csv", "nan")
    fx.av1_corrupt(root / "train" / "data" / "2.csv", "no_target")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        s = load_split("argoverse1", "train", opts(root, tmp_path, on_error="skip"))
    assert [sc.scenario_id for sc in s.scenarios] == ["0", "3"]
    sk = s.report["skipped_files"]
    assert [Path(x["file"]).name for x in sk] == ["1.csv", "2.csv"]
    assert [x["kind"] for x in sk] == ["NaN or inf", "no target"] and sk[0]["row"] == 7
    assert s.report["skipped_by_kind"] == {"NaN or inf": 1, "no target": 1}
    err = capsys.readouterr().err
    assert "skipped 2 malformed file(s)" in err and "1.csv, line 7" in err and "2.csv" in err


def test_bad_vector_map_names_file_and_line(tmp_path):
    root = tmp_path / "av1"
    write_fixture(root / "train" / "data" / "5.csv", 5)
    xml = root / "map_files" / fx.AV1_MAP_NAMES["PIT"]
    fx.write_av1_map(xml, fx.av1_map_lanes(np.random.default_rng(0), (2230.0, 770.0)))
    lines = xml.read_text().splitlines()
    lines[3] = '  <node id="2" x="1.0" y= />'  # line 4: an attribute without a value
    xml.write_text("\n".join(lines))
    a1map._MAPS.clear()
    with pytest.raises(DatasetFormatError) as ei:
        load_split("argoverse1", "train", opts(root, tmp_path))
    assert xml.name in str(ei.value) and "not valid XML" in str(ei.value) and ei.value.row == 4


def test_cache_rebuilds_when_csv_or_map_touched(tmp_path, monkeypatch):
    root = tmp_path / "av1"
    path = root / "train" / "data" / "9.csv"
    write_fixture(path, 9)
    o = opts(root, tmp_path)
    calls = []
    orig = a1.Argoverse1.build
    monkeypatch.setattr(a1.Argoverse1, "build", lambda self, *a, **k: calls.append(1) or orig(self, *a, **k))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        k1 = load_split("argoverse1", "train", o).cache_key
        load_split("argoverse1", "train", o)
        assert len(calls) == 1
        st = path.stat()
        os.utime(path, ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))  # touch: same bytes, new mtime
        assert load_split("argoverse1", "train", o).cache_key == k1 and len(calls) == 1  # the key reads contents
        path.write_text(path.read_text().replace("\n", "\n\n", 1))  # one more blank line: other bytes, same data
        k2 = load_split("argoverse1", "train", o).cache_key
        assert len(calls) == 2 and k2 != k1
        fx.write_av1_map(root / "map_files" / fx.AV1_MAP_NAMES["PIT"],
                         fx.av1_map_lanes(np.random.default_rng(0), (2230.0, 770.0)))
        s = load_split("argoverse1", "train", o)
    assert len(calls) == 3 and s.cache_key not in (k1, k2) and s.has_map


def test_city_without_map_is_map_free_with_a_warning(tmp_path):
    root = tmp_path / "av1"
    pit = write_fixture(root / "train" / "data" / "1.csv", 1, city="PIT")
    write_fixture(root / "train" / "data" / "2.csv", 2, city="MIA")
    last = pit.tracks[pit.agent]["xy"][19]
    fx.write_av1_map(root / "map_files" / fx.AV1_MAP_NAMES["PIT"],
                     fx.av1_map_lanes(np.random.default_rng(0), tuple(last), roads=[fx.Road(tuple(last), 0.0, 0.0)]))
    with pytest.warns(UserWarning, match=r"no vector map for cities \['MIA'\]"):
        s = load_split("argoverse1", "train", opts(root, tmp_path))
    by_city = {sc.diagnostics["city"]: sc for sc in s.scenarios}
    assert by_city["PIT"].lanes is not None and by_city["PIT"].lanes.num_nodes > 0 and by_city["MIA"].lanes is None
    assert s.has_map and s.report["map"]["scenarios_without_map_by_city"] == {"MIA": 1}


@pytest.mark.parametrize("content, problem", [
    (b"", "empty file (0 bytes), expected an Argoverse 1 scenario CSV"),
    (b"TIMESTAMP,TRACK_ID,OBJECT_TYPE,X,Y,CITY_NAME\n", "header only: the file has no data rows"),
    (bytes(range(256)) * 2, "binary content at byte 0: not an Argoverse 1 scenario CSV"),
])
def test_empty_header_only_and_binary_files_say_so(tmp_path, content, problem):
    path = tmp_path / "1.csv"
    path.write_bytes(content)
    with pytest.raises(DatasetFormatError) as ei:
        a1.read_csv(path)
    assert str(ei.value) == f"{path}: {problem}"

