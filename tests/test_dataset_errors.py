"""Shared adapter machinery: errors, roots, the parse loop (pool, order, skip, cap), the data CLI."""

from __future__ import annotations

import argparse
import io
import json
import pickle
import sys
from collections import Counter
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).parent))
import fixtures_real as fx  # noqa: E402

from trajrobust.api import DatasetOptions  # noqa: E402
from trajrobust.datasets import raw  # noqa: E402
from trajrobust.datasets.cache import load_split  # noqa: E402
from trajrobust.datasets.raw import DatasetFormatError, FileResult, parse_files

SMALL = dict(num_tracks=12, num_roads=2, segments=2, points=(5, 7))


def test_error_names_file_row_problem_and_survives_pickling():
    e = DatasetFormatError("/data/train/data/12.csv", 7, "column X: unparsable number 'abc'", kind="unparsable number")
    assert str(e) == "/data/train/data/12.csv, line 7: column X: unparsable number 'abc'"
    e2 = pickle.loads(pickle.dumps(e))  # crosses the worker-process boundary like this
    assert (e2.file, e2.row, e2.problem, e2.kind, str(e2)) == (e.file, e.row, e.problem, e.kind, str(e))
    assert DatasetFormatError("f.parquet", 3, "p", row_kind="row").to_json()["message"] == "f.parquet, row 3: p"
    assert str(DatasetFormatError("f.json", None, "bad")) == "f.json: bad"
    assert isinstance(e, ValueError)


def test_root_missing_or_none_is_a_clear_error(tmp_path):
    for name in ("argoverse1", "argoverse2", "apolloscape"):
        with pytest.raises(ValueError, match=f"dataset '{name}' reads real files: give its root folder"):
            load_split(name, "train", DatasetOptions(root=None, cache_dir=tmp_path))
        with pytest.raises(FileNotFoundError, match="does not exist"):
            load_split(name, "train", DatasetOptions(root=tmp_path / "nope", cache_dir=tmp_path))
    (tmp_path / "empty").mkdir()
    with pytest.raises(FileNotFoundError, match=r"no files for split 'val'.*expected layout"):
        load_split("argoverse2", "val", DatasetOptions(root=tmp_path / "empty", cache_dir=tmp_path))
    with pytest.raises(ValueError, match="has no split 'test'"):
        load_split("argoverse1", "test", DatasetOptions(root=tmp_path / "empty", cache_dir=tmp_path))


def test_a_broken_link_among_the_files_is_an_error_naming_it(tmp_path):
    folder = tmp_path / "prediction_train"
    folder.mkdir()
    (folder / "result_1_1_frame.txt").write_text("1 1 1 0.0 0.0 0 4 2 1.5 0.0\n")
    (folder / "result_2_1_frame.txt").symlink_to(tmp_path / "gone.txt")
    with pytest.raises(DatasetFormatError, match=r"result_2_1_frame.txt: matches \*.txt but is not a readable file"):
        raw.list_files(folder, "*.txt")
    (folder / "result_2_1_frame.txt").unlink()
    assert [p.name for p in raw.list_files(folder, "*.txt")] == ["result_1_1_frame.txt"]


# a toy per-file parser: file "k.txt" holds k; k % 5 == 3 is malformed, k % 7 == 6 unusable
def _toy(path: Path, ctx) -> FileResult:
    k = int(path.read_text())
    if k % 5 == 3:
        raise DatasetFormatError(path, k, f"bad value {k}", kind="bad value")
    res = FileResult(unusable=Counter())
    if k % 7 == 6:
        res.unusable["unusable toy"] += 1
        return res
    res.scenarios = [(k, ctx), (k, ctx * 2)]
    res.tracks, res.dts = [np.full((4, 2), float(k))], [0.1]
    return res


@pytest.fixture()
def toy_files(tmp_path):
    files = []
    for k in range(40):
        p = tmp_path / f"{k:03d}.txt"
        p.write_text(str(k))
        files.append(p)
    return files


def test_pool_and_serial_give_identical_ordered_results(toy_files):
    serial = parse_files(_toy, toy_files, 10, on_error="skip", workers=1)
    pooled = parse_files(_toy, toy_files, 10, on_error="skip", workers=2, min_parallel=4)
    assert pooled.workers == 2 and serial.workers == 1
    assert pooled.scenarios == serial.scenarios and pooled.skipped == serial.skipped
    assert [s[0] for s in serial.scenarios[::2]] == [k for k in range(40) if k % 5 != 3 and k % 7 != 6]
    assert [int(Path(s["file"]).stem) for s in serial.skipped] == [k for k in range(40) if k % 5 == 3]
    n_unusable = sum(1 for k in range(40) if k % 7 == 6 and k % 5 != 3)
    assert serial.unusable == pooled.unusable == Counter({"unusable toy": n_unusable}) and n_unusable == 4
    assert [t[0, 0] for t in pooled.tracks] == [t[0, 0] for t in serial.tracks]


def test_raise_mode_propagates_from_the_pool_with_its_fields(toy_files):
    with pytest.raises(DatasetFormatError) as ei:
        parse_files(_toy, toy_files, 0, on_error="raise", workers=2, min_parallel=4)
    assert ei.value.row == 3 and ei.value.file.endswith("003.txt") and ei.value.kind == "bad value"
    with pytest.raises(ValueError, match="on_error must be"):
        parse_files(_toy, toy_files, 0, on_error="ignore")


def test_cap_stops_after_the_first_scenarios(toy_files):
    for workers in (1, 2):
        out = parse_files(_toy, toy_files, 1, on_error="skip", cap=5, workers=workers, min_parallel=4)
        assert [s[0] for s in out.scenarios] == [0, 0, 1, 1, 2]
    assert parse_files(_toy, toy_files, 1, on_error="skip", cap=5, workers=1).files_read == 3


def test_summary_lists_skips_and_unusable_then_truncates():
    skipped = [DatasetFormatError(f"{i}.csv", i + 1, "bad").to_json() for i in range(25)]
    rep = {"scenarios": 3, "files_read": 28, "skipped_files": skipped, "unusable": {"target too short": 2}}
    buf = io.StringIO()
    raw.print_summary("argoverse1", "train", rep, stream=buf)
    text = buf.getvalue()
    assert "skipped 25 malformed file(s)" in text and "0.csv, line 1: bad" in text
    assert "... and 5 more" in text and "24.csv" not in text and "2 x target too short" in text
    buf = io.StringIO()
    raw.print_summary("x", "y", {"skipped_files": [], "unusable": {}}, stream=buf)
    assert buf.getvalue() == ""


def test_size_cap_through_the_dataset_options(tmp_path):
    root = tmp_path / "av2"
    scs = fx.write_av2_root(root, "train", 4, seed=1, **SMALL)
    s = load_split("argoverse2", "train", DatasetOptions(root=root, cache_dir=tmp_path / "c", sizes={"train": 2}))
    from trajrobust.datasets.sampling import keyed_order, sampling_key

    ids = sorted(x.scenario_id for x in scs)
    drawn = sorted(ids[i] for i in keyed_order(4, sampling_key("argoverse2", "train", 2))[:2])
    assert [x.scenario_id for x in s.scenarios] == drawn  # the keyed draw, kept in file order
    assert s.report["files_read"] == 2 and s.report["files_total"] == 4


def test_limits_cache_computes_once(tmp_path):
    from trajrobust.datasets.limits import PhysicalLimits

    calls = []

    def compute():
        calls.append(1)
        return PhysicalLimits(1.0, 2.0, 3.0, 4.0, 5.0, source="test")

    a = raw.limits_cached(tmp_path, "argoverse2", {"k": 1}, compute)
    b = raw.limits_cached(tmp_path, "argoverse2", {"k": 1}, compute)
    c = raw.limits_cached(tmp_path, "argoverse2", {"k": 2}, compute)
    assert a == b == c and len(calls) == 2


def _parser() -> argparse.ArgumentParser:
    from trajrobust.cli.data import add_data_parser, add_perf_data_parser

    ap = argparse.ArgumentParser(prog="bench")
    sub = ap.add_subparsers(dest="command", required=True)
    add_data_parser(sub)
    perf = sub.add_parser("perf").add_subparsers(dest="perf_command", required=True)
    add_perf_data_parser(perf)
    return ap


def test_cli_inspect_export_perf(tmp_path, capsys, monkeypatch):
    root = tmp_path / "av2"
    scs = fx.write_av2_root(root, "train", 3, seed=2, **SMALL)
    fx.av2_corrupt(scs[0], "duplicate")
    monkeypatch.setenv("TRAJROBUST_CACHE", str(tmp_path / "envcache"))
    ap = _parser()
    args = ap.parse_args(["data", "inspect", "--dataset", "argoverse2", "--root", str(root), "--on-error", "skip",
                          "--json"])
    assert args.cache_dir == tmp_path / "envcache" and args.split is None
    assert args.func(args) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["split"] == "train" and info["scenarios"] == 2 and info["skipped"]["by_reason"] == {"duplicate": 1}
    assert sum(info["lateral"].values()) == 2 and info["has_map"] is True and info["limits"]["speed"] > 0
    assert (tmp_path / "envcache" / "datasets" / "argoverse2").is_dir()
    # the text printer names the skipped file
    args = ap.parse_args(["data", "inspect", "--dataset", "argoverse2", "--root", str(root), "--on-error", "skip"])
    args.func(args)
    text = capsys.readouterr().out
    assert scs[0].parquet.name in text and "physical limits" in text and "lateral labels" in text
    assert "from 2 of 3 files (1 skipped)" in text  # the skipped file is not counted among those read
    # raise mode stops on the malformed file
    args = ap.parse_args(["data", "export", "--dataset", "argoverse2", "--root", str(root), "--out",
                          str(tmp_path / "x.npz")])
    with pytest.raises(DatasetFormatError, match="duplicate"):
        args.func(args)
    args = ap.parse_args(["data", "export", "--dataset", "argoverse2", "--root", str(root), "--split", "train",
                          "--on-error", "skip", "--out", str(tmp_path / "x.npz")])
    assert args.func(args) == 0
    with np.load(tmp_path / "x.npz", allow_pickle=False) as z:
        assert set(z.files) == {"scenario_id", "hist", "fut", "lat_label", "headway", "dt"}
        assert z["hist"].shape == (2, 20, 2) and z["fut"].shape == (2, 30, 2) and z["scenario_id"].dtype.kind == "U"
        good = {sc.scenario_id: sc for sc in scs[1:]}
        for sid, h in zip(z["scenario_id"], z["hist"]):
            np.testing.assert_array_equal(h, good[str(sid)].tracks[good[str(sid)].focal]["xy"][30:50])
    args = ap.parse_args(["perf", "data", "--dataset", "argoverse2", "--root", str(root), "--on-error", "skip",
                          "--repeats", "1", "--json"])
    capsys.readouterr()
    assert args.func(args) == 0
    r = json.loads(capsys.readouterr().out)
    assert r["scenarios"] == 2 and r["first_parse_scen_per_s"] > 0 and r["reload_scen_per_s"] > 0
    assert r["reload_speedup"] == pytest.approx(r["first_parse_s"] / r["reload_s"])


def test_the_fingerprint_reads_contents_not_times_or_folders(tmp_path, monkeypatch):
    """Issue 28: (name, size, mtime) gave the same files copied elsewhere another key, so a user's
    download never matched a card and a re-provisioned dataset retrained every model."""
    import shutil

    from trajrobust.datasets import fingerprint

    monkeypatch.setenv("TRAJROBUST_HASH_CACHE", str(tmp_path / "memo"))
    a = tmp_path / "a"
    (a / "d").mkdir(parents=True)
    for i in range(3):
        (a / "d" / f"{i}.txt").write_text(f"row {i}\n")
    files = lambda root: sorted((root / "d").glob("*.txt"))  # noqa: E731
    first = fingerprint.fingerprint_files(files(a), a)
    b = tmp_path / "b"
    shutil.copytree(a, b, copy_function=shutil.copy)  # new times, new folder
    assert fingerprint.fingerprint_files(files(b), b) == first
    # a rerun reads no file: the memo answers (made unreadable: a read would fail)
    reads = []
    real_open = open
    monkeypatch.setattr("builtins.open", lambda *x, **k: reads.append(x[0]) or real_open(*x, **k))
    assert fingerprint.fingerprint_files(files(b), b) == first and not [r for r in reads if str(r).endswith(".txt")]
    monkeypatch.setattr("builtins.open", real_open)
    (b / "d" / "1.txt").write_text("row X\n")  # same size, other bytes
    assert fingerprint.fingerprint_files(files(b), b) != first
    monkeypatch.setenv("TRAJROBUST_HASH_CACHE", "off")
    assert fingerprint.fingerprint_files(files(a), a) == first
