"""A size cap samples the whole split, stratified by file, with a keyed RNG (datasets/sampling.py)."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).parent))
import fixtures_real as fx  # noqa: E402
from real_data import apolloscape_root  # noqa: E402

from trajrobust.api import DatasetOptions  # noqa: E402
from trajrobust.datasets import apolloscape as ap  # noqa: E402
from trajrobust.datasets.cache import load_split  # noqa: E402
from trajrobust.datasets.sampling import allocate, files_covered, stratified_indices  # noqa: E402


def test_allocation_is_proportional_bounded_and_exact():
    counts = [500, 10, 0, 240, 1, 249]
    share = allocate(counts, 100, "k")
    assert share.sum() == 100 and (share <= counts).all()
    exact = np.asarray(counts) * 100 / sum(counts)
    assert (np.abs(share - exact) < 1).all()  # largest remainder: every share within one of its quota
    assert (allocate(counts, 5000, "k") == counts).all()  # a cap beyond the split keeps it whole


def test_draw_is_keyed_sorted_and_covers_the_files():
    counts = [300, 40, 120, 7, 90]
    a = stratified_indices(counts, 60, "apolloscape/val/cap=60")
    assert (a == stratified_indices(counts, 60, "apolloscape/val/cap=60")).all()  # same key, same draw
    assert not np.array_equal(a, stratified_indices(counts, 60, "apolloscape/test/cap=60"))
    assert len(np.unique(a)) == 60 and (np.diff(a) > 0).all() and a.max() < sum(counts)
    assert files_covered(counts, a) == 5
    bounds = np.cumsum(counts)
    per_file = np.bincount(np.searchsorted(bounds, a, side="right"), minlength=len(counts))
    assert (per_file == allocate(counts, 60, "apolloscape/val/cap=60")).all()
    # not the first scenarios of each file: the draw spreads within files too
    assert per_file[0] == 32 and a[per_file[0] - 1] > 40


def _apollo_root(tmp_path: Path, split: str, files: int) -> Path:
    root = tmp_path / "apollo"
    n = 0
    for i in range(files):
        while ap.split_of(f"result_{n}_1_frame.txt") != split:
            n += 1
        fx.write_apollo_txt(root / "prediction_train" / f"result_{n}_1_frame.txt",
                            fx.apollo_rows(np.random.default_rng(i), num_frames=24, vehicles=3, others=2))
        n += 1
    return root


def test_capped_fixture_split_draws_from_every_file_in_file_order(tmp_path):
    root = _apollo_root(tmp_path, "train", 4)
    opts = lambda cap: DatasetOptions(root=root, cache_dir=tmp_path / "cache", sizes={"train": cap})  # noqa: E731
    whole = load_split("apolloscape", "train", opts(None)).scenarios
    capped = load_split("apolloscape", "train", opts(12)).scenarios
    ids = [s.scenario_id for s in whole]
    got = [s.scenario_id for s in capped]
    assert len(got) == 12 and set(got) <= set(ids)
    assert got == sorted(got, key=ids.index)  # kept in file order
    assert len({i.rsplit("-f", 1)[0] for i in got}) == 4  # every file, not the first file's windows
    assert got != ids[:12]
    report = load_split("apolloscape", "train", opts(12)).report
    assert report["sampling"] == {"rule": "stratified-by-file-1", "cap": 12, "files_with_scenarios": 4}
    assert report["cv_ade_m"] > 0


def test_one_scenario_files_are_read_in_a_keyed_order(tmp_path):
    root = tmp_path / "av1"
    for i in range(10):
        fx.write_av1_scenario(root / "train" / "data" / f"{1000 + i}.csv", np.random.default_rng(i))
    with pytest.warns(UserWarning, match="no vector map"):
        capped = load_split("argoverse1", "train",
                            DatasetOptions(root=root, cache_dir=tmp_path / "c", sizes={"train": 4}))
    got = [s.scenario_id for s in capped.scenarios]
    assert len(got) == 4 and got == sorted(got) and got != ["1000", "1001", "1002", "1003"]
    assert capped.report["files_read"] == 4  # the cap stops the reading: no whole-split parse


def test_real_apolloscape_val_cap_draws_from_most_files(tmp_path):
    """The issue's check: ApolloScape val, cap 1,000, came from 3 of 13 files in sorted-file order."""
    root = apolloscape_root()
    s = load_split("apolloscape", "val", DatasetOptions(root=root, cache_dir=tmp_path / "c", sizes={"val": 1000}))
    files = {sc.scenario_id.rsplit("-f", 1)[0] for sc in s.scenarios}
    total = s.report["files_total"]
    assert len(s.scenarios) == 1000 and total == 13
    assert len(files) >= 0.8 * total and s.report["sampling"]["files_with_scenarios"] == len(files)
    assert 2.0 < s.report["cv_ade_m"] < 4.0


def test_inspect_reports_the_draw_and_the_cv_ade(tmp_path):
    import io

    from trajrobust.cli.data import inspect_split, print_inspect

    root = _apollo_root(tmp_path, "val", 3)
    info = inspect_split("apolloscape", root, "val",
                         DatasetOptions(root=root, cache_dir=tmp_path / "c", sizes={"val": 10}))
    assert info["scenarios"] == 10 and info["sampling"]["files_with_scenarios"] == 3
    whole = [s for s in load_split("apolloscape", "val", DatasetOptions(root=root, cache_dir=tmp_path / "c")).scenarios]
    assert 0 < info["cv_ade_m"] and info["cv_ade_m"] != pytest.approx(0.0)
    buf = io.StringIO()
    print_inspect(info, buf)
    text = buf.getvalue()
    assert "cap 10, stratified by file: scenarios from 3 of 3 files" in text and "constant vel.    ADE" in text
    assert len(whole) > 10
