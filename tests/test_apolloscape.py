"""ApolloScape adapter: the real sample file and fixture files (CRLF, space-separated)."""

from __future__ import annotations

import shutil
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).parent))
import fixtures_real as fx  # noqa: E402

from trajrobust.api import DatasetOptions  # noqa: E402
from trajrobust.datasets import apolloscape as ap  # noqa: E402
from trajrobust.datasets.cache import load_split  # noqa: E402
from trajrobust.datasets.raw import DatasetFormatError

SAMPLE = Path("/work/shared/samples/apolloscape_result_9049_4_frame.txt")
if not SAMPLE.exists():
    SAMPLE = Path(__file__).resolve().parents[2] / "shared" / "samples" / "apolloscape_result_9049_4_frame.txt"


def opts(root: Path, tmp: Path, **kw) -> DatasetOptions:
    return DatasetOptions(root=root, cache_dir=tmp / "cache", **kw)


def name_in(split: str, start: int = 0) -> str:
    """A file name that our hash split puts in ``split``."""
    n = start
    while ap.split_of(f"result_{n}_1_frame.txt") != split:
        n += 1
    return f"result_{n}_1_frame.txt"


def parse_raw(path: Path) -> dict[tuple[int, int], list[float]]:
    """(frame, object) -> the row's ten values, read with plain Python."""
    out = {}
    for line in path.read_bytes().decode().split("\r\n"):
        if line:
            v = [float(x) for x in line.split(" ")]
            out[(int(v[0]), int(v[1]))] = v
    return out


def test_split_rule_is_deterministic_and_documented():
    names = [f"result_{i}_{j}_frame.txt" for i in range(40) for j in range(1, 4)]
    splits = [ap.split_of(n) for n in names]
    assert splits == [ap.split_of(n) for n in names]
    share = {s: splits.count(s) / len(splits) for s in ("train", "val", "test")}
    assert 0.55 < share["train"] < 0.85 and share["val"] > 0.05 and share["test"] > 0.05
    assert ap.split_of("result_9049_4_frame.txt") == "train"


def test_real_sample_counts_unusable_tracks(tmp_path):
    root = tmp_path / "apollo"
    dst = root / "prediction_train" / SAMPLE.name
    dst.parent.mkdir(parents=True)
    shutil.copyfile(SAMPLE, dst)
    assert b"\r\n" in dst.read_bytes()
    s = load_split("apolloscape", "train", opts(root, tmp_path))
    rows = parse_raw(SAMPLE)
    frames_of: dict[int, set[int]] = {}
    types: dict[int, int] = {}
    for (f, o), v in rows.items():
        frames_of.setdefault(o, set()).add(f)
        types[o] = int(v[2])
    # no vehicle of this file is present in 12 consecutive frames: nothing usable, but all counted
    longest = {o: max(sum(1 for k in range(12) if f + k in fr) for f in fr) for o, fr in frames_of.items()}
    vehicles = [o for o, t in types.items() if t in (1, 2)]
    assert max(longest[o] for o in vehicles) < 12 and len(s) == 0
    un = s.report["unusable"]
    assert un["vehicle track never present in 12 consecutive frames"] == len(vehicles)
    for t in (3, 4):
        assert un[f"track not a vehicle (object_type {t})"] == sum(1 for v in types.values() if v == t)
    assert un["file with no usable window"] == 1
    # limits: Zhang's constants by default; computed: vehicle runs of >= 4 consecutive frames, 0.5 s apart
    assert s.limits == ap.ZHANG_LIMITS
    computed = load_split("apolloscape", "train", opts(root, tmp_path, reference_limits=False))
    assert np.isfinite(computed.limits.as_array()).all() and "9 vehicle tracks" in computed.limits.source


def test_real_sample_windows_with_shorter_protocol(tmp_path, monkeypatch):
    """The real file's rows reach the scenarios unchanged (protocol shortened to fit its tracks)."""
    monkeypatch.setattr(ap, "T_HIST", 3)
    monkeypatch.setattr(ap, "T_FUT", 3)
    root = tmp_path / "apollo"
    (root / "prediction_train").mkdir(parents=True)
    shutil.copyfile(SAMPLE, root / "prediction_train" / SAMPLE.name)
    res = ap.parse(root / "prediction_train" / SAMPLE.name, ap.Context(root, False, 1))
    rows = parse_raw(SAMPLE)
    assert res.scenarios
    for sc in res.scenarios:
        f0, obj = sc.diagnostics["first_frame"], sc.diagnostics["target_object"]
        np.testing.assert_array_equal(sc.hist_xy_m, [rows[(f0 + k, obj)][3:5] for k in range(3)])
        np.testing.assert_array_equal(sc.fut_xy_m, [rows[(f0 + 3 + k, obj)][3:5] for k in range(3)])
        assert sc.heading_rad == rows[(f0 + 2, obj)][9] and rows[(f0, obj)][2] in (1, 2)
        want = sorted(o for (f, o), v in rows.items() if f == f0 + 2 and o != obj and v[2] != 5)
        assert sorted(sc.diagnostics["nbr_object_ids"]) == want


def test_fixture_windows_targets_neighbours(tmp_path):
    root = tmp_path / "apollo"
    path = root / "prediction_train" / name_in("train")
    raw = fx.write_apollo_txt(path, fx.apollo_rows(np.random.default_rng(0), num_frames=20, vehicles=3, others=5))
    s = load_split("apolloscape", "train", opts(root, tmp_path))
    rows = parse_raw(path)
    full = {o for o in {k[1] for k in rows} if all((f, o) in rows for f in range(20)) and rows[(0, o)][2] in (1, 2)}
    assert len(s) == 9 * len(full) and s.dt_s == 0.5 and s.t_hist == 6 and s.t_fut == 6 and not s.has_map
    for sc in s.scenarios:
        f0, obj = sc.diagnostics["first_frame"], sc.diagnostics["target_object"]
        assert obj in full and sc.lanes is None
        np.testing.assert_array_equal(sc.hist_xy_m, [rows[(f0 + k, obj)][3:5] for k in range(6)])
        np.testing.assert_array_equal(sc.fut_xy_m, [rows[(f0 + 6 + k, obj)][3:5] for k in range(6)])
        assert sc.heading_rad == rows[(f0 + 5, obj)][9]
        want = sorted(o for (f, o), v in rows.items() if f == f0 + 5 and o != obj and v[2] != 5)
        assert sorted(sc.diagnostics["nbr_object_ids"]) == want
        for i, o in enumerate(sc.diagnostics["nbr_object_ids"]):
            for k in range(6):
                assert sc.nbr_valid[i, k] == ((f0 + k, o) in rows)
                if sc.nbr_valid[i, k]:
                    np.testing.assert_array_equal(sc.nbr_hist_xy_m[i, k], rows[(f0 + k, o)][3:5])
    ids = [sc.scenario_id for sc in s.scenarios]
    assert len(set(ids)) == len(ids)
    s2 = load_split("apolloscape", "train", opts(root, tmp_path / "b", extra={"window_stride": 3}))
    assert len(s2) == 3 * len(full)
    assert raw.rows.shape[1] == 10


def test_zero_coordinate_is_a_real_value(tmp_path):
    root = tmp_path / "apollo"
    rows = fx.apollo_rows(np.random.default_rng(1), num_frames=12, vehicles=1, others=0)
    rows[3, 3] = 0.0
    path = root / "prediction_train" / name_in("train")
    fx.write_apollo_txt(path, rows)
    s = load_split("apolloscape", "train", opts(root, tmp_path))
    assert len(s) == 1 and s.scenarios[0].hist_xy_m[3, 0] == 0.0


def test_limits_warning_without_train_split(tmp_path):
    root = tmp_path / "apollo"
    fx.write_apollo_txt(root / "prediction_train" / name_in("val"), fx.apollo_rows(np.random.default_rng(2)))
    with pytest.warns(UserWarning, match="no 'train' split; physical limits come from split 'val'"):
        s = load_split("apolloscape", "val", opts(root, tmp_path, reference_limits=False))
    assert len(s) > 0
    # the declared reference limits need no training split
    assert load_split("apolloscape", "val", opts(root, tmp_path)).limits == ap.ZHANG_LIMITS
    with pytest.raises(FileNotFoundError, match="no files for split 'train'"):
        load_split("apolloscape", "train", opts(root, tmp_path))


@pytest.mark.parametrize("kind, problem", [
    ("missing_column", "9 fields, expected 10"),
    ("unparsable", "column position_x: unparsable number 'x12'"),
    ("nan", "column position_y is 'nan'"),
    ("inf", "column position_x is '-inf'"),
    ("duplicate", "duplicate (frame_id"),
    ("bad_type_value", "object_type 9 is not one of 1-5"),
    ("huge_frame", "frame_id 2e+09 is implausible"),
    ("jump", "m in 0.5 s from line"),
])
def test_malformed_file_names_file_line_problem(tmp_path, kind, problem):
    root = tmp_path / "apollo"
    path = root / "prediction_train" / name_in("train")
    fx.write_apollo_txt(path, fx.apollo_rows(np.random.default_rng(3)))
    line = fx.apollo_corrupt(path, kind)
    with pytest.raises(DatasetFormatError) as ei:
        load_split("apolloscape", "train", opts(root, tmp_path))
    msg = str(ei.value)
    assert path.name in msg and problem in msg and f"line {line}:" in msg, msg


def test_skip_mode_and_stride_option(tmp_path):
    root = tmp_path / "apollo"
    good = root / "prediction_train" / name_in("train")
    bad = root / "prediction_train" / name_in("train", start=int(good.name.split("_")[1]) + 1)
    fx.write_apollo_txt(good, fx.apollo_rows(np.random.default_rng(4)))
    fx.write_apollo_txt(bad, fx.apollo_rows(np.random.default_rng(5)))
    fx.apollo_corrupt(bad, "duplicate")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        s = load_split("apolloscape", "train", opts(root, tmp_path, on_error="skip"))
    assert len(s) > 0 and {sc.diagnostics["file"] for sc in s.scenarios} == {f"prediction_train/{good.name}"}
    assert [Path(x["file"]).name for x in s.report["skipped_files"]] == [bad.name]
    with pytest.raises(ValueError, match="window_stride"):
        load_split("apolloscape", "train", opts(root, tmp_path, extra={"window_stride": 0}))


def test_a_copy_elsewhere_with_new_times_has_the_same_dataset_key(tmp_path, monkeypatch):
    """Issue 28: the adapter's fingerprint once held the root's path (and before that the files'
    mtimes), so a user's download, or the release provisioned again, got other run keys."""
    import os

    from trajrobust.datasets.cache import split_cache_key

    monkeypatch.setenv("TRAJROBUST_HASH_CACHE", str(tmp_path / "memo"))
    a = tmp_path / "download" / "apollo"
    for split in ("train", "val", "test"):
        fx.write_apollo_txt(a / "prediction_train" / name_in(split), fx.apollo_rows(np.random.default_rng(3)))
    b = tmp_path / "elsewhere" / "copy"
    shutil.copytree(a, b, copy_function=shutil.copy)
    for p in (b / "prediction_train").iterdir():
        os.utime(p, ns=(10**18, 10**18))  # other modification times
    keys = lambda root: {s: split_cache_key("apolloscape", s, opts(root, tmp_path)) for s in ("train", "val", "test")}  # noqa: E731
    assert keys(b) == keys(a)
    (b / "prediction_train" / name_in("val")).write_bytes(b"0 1 1 0.0 0.0 0 4 2 1.5 0.0\r\n")
    changed = keys(b)
    assert changed["val"] != keys(a)["val"] and changed["train"] == keys(a)["train"]
