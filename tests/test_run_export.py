"""The run export behind results/<preset>/ (`bench tables --export-runs`, `--from`), the one
configuration per table rule, and the provenance refusals."""

from __future__ import annotations

import json
from dataclasses import replace

import pytest

import _tracking_fixture
from test_tables import CELLS, fake_result
from trajrobust.cli import main
from trajrobust import store
from trajrobust.report import data as RD, load as RL, paper as RP, tables as T, writers as RW  # noqa: F401
from trajrobust.report.compare import compare_exact
from trajrobust.store.source import ExportSource


@pytest.fixture(scope="module")
def smoke_store(tmp_path_factory):
    uri = _tracking_fixture.fresh_store(tmp_path_factory.mktemp("store"))
    for cell in CELLS:
        store.log_run(fake_result(*cell), tracking_uri=uri)
    return uri


@pytest.fixture(scope="module")
def published(smoke_store, tmp_path_factory):
    out = tmp_path_factory.mktemp("published")
    RW.write_all(out, tracking_uri=smoke_store, preset="smoke", bootstrap=100, allow_dirty=True, allow_mixed=True,
                export_runs=True)
    return out


def test_export_rebuilds_every_file_byte_for_byte(published, tmp_path):
    runs = published / "runs"
    manifest = json.loads((runs / "manifest.json").read_text())
    assert manifest["runs"] == len(CELLS) and manifest["preset"] == "smoke"
    assert sum(p.stat().st_size for p in runs.iterdir()) < 5_000_000
    # through the command a user types, reading nothing but the export
    assert main(["tables", "--from", str(runs), "--out", str(tmp_path / "q"), "--bootstrap", "100",
                 "--allow-dirty", "--allow-mixed", "--tracking-uri", f"sqlite:///{tmp_path}/absent.db"]) == 0
    assert compare_exact(published, tmp_path / "q") == []
    # and a changed number would be caught
    t2 = tmp_path / "q" / "table2.csv"
    t2.write_text(t2.read_text().replace("3.", "4.", 1))
    assert any("table2.csv" in p for p in compare_exact(published, tmp_path / "q"))


@pytest.mark.slow
def test_records_are_split_into_files_under_the_size_limit_and_rebuild_the_same(published, smoke_store, tmp_path,
                                                                               monkeypatch):
    from trajrobust.store import source as SRC

    whole = json.loads((published / "runs" / "manifest.json").read_text())
    assert len(set(whole["records"].values())) == 1
    # the report's columns only: the store keeps the rest
    import pandas as pd

    cols = set(pd.read_parquet(published / "runs" / "records-0.parquet").columns)
    planning = {c for c in cols if SRC.PLANNING_RECORD_COLUMN.match(c)}
    assert cols - planning <= set(SRC.REPORT_RECORD_COLUMNS) | {"run_id"}
    assert {"adv_ade", "ade", "scenario_id"} <= cols  # (a real run's planning columns: tests/test_verify.py)
    limit = max(p.stat().st_size for p in (published / "runs").glob("records-*.parquet")) // 3
    monkeypatch.setattr(SRC, "RECORDS_FILE_BYTES", limit)
    monkeypatch.setattr(SRC._records_chunks, "__defaults__", (limit,))
    out = tmp_path / "split"
    RW.write_all(out, tracking_uri=smoke_store, preset="smoke", bootstrap=100, allow_dirty=True, allow_mixed=True,
                 export_runs=True)
    files = sorted((out / "runs").glob("records-*.parquet"))
    manifest = json.loads((out / "runs" / "manifest.json").read_text())
    assert len(files) >= 3 and sorted(set(manifest["records"].values())) == [f.name for f in files]
    per_file = {f.name: sum(v == f.name for v in manifest["records"].values()) for f in files}
    assert all(f.stat().st_size <= limit or per_file[f.name] == 1 for f in files)  # a run is never split
    assert main(["tables", "--from", str(out / "runs"), "--out", str(tmp_path / "q"), "--bootstrap", "100",
                 "--allow-dirty", "--allow-mixed"]) == 0
    assert compare_exact(published, tmp_path / "q") == []


def test_a_changed_export_file_is_refused_by_name(published, tmp_path):
    import shutil

    bad = tmp_path / "runs"
    shutil.copytree(published / "runs", bad)
    (bad / "configs.json").write_text((bad / "configs.json").read_text() + " ")
    with pytest.raises(ValueError, match=r"configs\.json: its SHA-256 differs"):
        ExportSource(bad)
    (bad / "manifest.json").unlink()
    with pytest.raises(FileNotFoundError, match="no run export here"):
        ExportSource(bad)


def test_meta_lists_each_cell_with_its_keys_and_budgets(published):
    meta = json.loads((published / "meta.json").read_text())
    cells = meta["cells"]
    assert len(cells) == len(CELLS)
    c = next(x for x in cells if (x["defense"], x["train_attack"], x["seed"]) == ("ssat", "ade", 1))
    assert c["result_key"] == "r-smoke-ssat-ade-1" and c["model_key"] == "m-smoke-ssat-ade-1" and c["run_id"]
    assert c["preset"] == {"name": "smoke"} and "dataset_cache_keys" in c
    assert meta["bootstrap"]["resamples"] == 100


def test_two_configurations_of_one_cell_are_an_error_naming_the_difference(tmp_path):
    uri = _tracking_fixture.fresh_store(tmp_path)
    a = fake_result("original", "none", 0)
    b = fake_result("original", "none", 0)
    b = replace(b, result_key="r-other", model_key="m-other", spec=replace(b.spec, label_fraction=0.5))
    run_a = store.log_run(a, tracking_uri=uri)
    store.log_run(b, tracking_uri=uri)
    with pytest.raises(RL.MixedConfigurationError, match=r"original/none/0: 2 configurations.*label_fraction"):
        RL.load_report_data(uri, preset="smoke")
    data = RL.load_report_data(uri, preset="smoke", where={"result_key": a.result_key})
    assert list(data.cells["run_id"]) == [run_a]
    # the same configuration run again (here on fewer attacks): two runs of one cell are an error
    # naming both, never "the latest wins"; one is left out by name
    c = fake_result("original", "none", 0)
    run_c = store.log_run(replace(c, result_key="r-fewer-attacks"), tracking_uri=uri)
    with pytest.raises(RL.DuplicateCellError, match=rf"original/none/0 has 2 runs \(.*{run_c[:8]}"):
        RL.load_report_data(uri, preset="smoke", where={"model_key": a.model_key})
    data = RL.load_report_data(uri, preset="smoke", where={"model_key": a.model_key}, exclude_runs=[run_c])
    assert list(data.cells["run_id"]) == [run_a]
    with pytest.raises(ValueError, match="no such logged parameter"):
        RL.load_report_data(uri, preset="smoke", where={"colour": "red"})


def test_dirty_or_mixed_cells_are_refused_unless_allowed():
    prov = {"git_dirty": True, "commits": ["a" * 40], "tables_code": {"git_dirty": "false"}}
    with pytest.raises(RW.ProvenanceError, match="uncommitted code.*--allow-dirty"):
        RW.check_provenance(prov, allow_dirty=False, allow_mixed=False)
    RW.check_provenance(prov, allow_dirty=True, allow_mixed=False)
    prov = {"git_dirty": False, "commits": ["a" * 40, "b" * 40], "tables_code": {"git_dirty": "false"}}
    with pytest.raises(RW.ProvenanceError, match="2 commits.*--allow-mixed"):
        RW.check_provenance(prov, allow_dirty=False, allow_mixed=False)
    RW.check_provenance(prov, allow_dirty=False, allow_mixed=True)
    prov = {"git_dirty": False, "commits": ["a" * 40], "tables_code": {"git_dirty": "true"}}
    with pytest.raises(RW.ProvenanceError, match="the tables code"):
        RW.check_provenance(prov, allow_dirty=False, allow_mixed=False)


def test_allowed_dirty_cells_say_so_in_every_provenance_line(published):
    meta = json.loads((published / "meta.json").read_text())
    if not meta["git_dirty"] and meta["tables_code"].get("git_dirty") != "true":
        pytest.skip("made from a clean checkout: nothing to say")
    for name in ("table2.md", "leaderboard.md", "claims.md"):
        assert "(uncommitted changes)" in (published / name).read_text()


def test_the_numeric_comparison_covers_the_leaderboard_entries(published, tmp_path):
    import shutil

    from trajrobust.report.compare import compare_leaderboard

    copy = tmp_path / "copy"
    shutil.copytree(published, copy)
    assert compare_leaderboard(published, copy, 1e-3) == []
    entry = next((copy / "leaderboard").rglob("ssat.json"))
    doc = json.loads(entry.read_text())
    doc["robust_error"]["mean"] += 0.01
    entry.write_text(json.dumps(doc))
    problems = compare_leaderboard(published, copy, 1e-3)
    assert problems and "robust_error.mean" in problems[0]


def test_option_runs_stay_out_of_the_tables_and_draw_the_mixup_sweep(tmp_path):
    from trajrobust.report import figures

    uri = _tracking_fixture.fresh_store(tmp_path)
    for d, ta in (("original", "none"), ("standard-at", "ade"), ("ssat", "ade")):
        store.log_run(fake_result(d, ta, 0), tracking_uri=uri)
    for ratio, opts in ((2.0, {}), (4.0, {"mixup_ratio": 4.0}), (0.5, {"mixup_ratio": 0.5})):
        r = fake_result("mixup-ssat", "ade", 0)
        r = replace(r, result_key=f"r-mix-{ratio}", model_key=f"m-mix-{ratio}",
                    config=replace(r.config, defense_options=opts),
                    spec=replace(r.spec, defense_config={"mixup_ratio": ratio}))
        store.log_run(r, tracking_uri=uri)
    data = RL.load_report_data(uri, preset="smoke")  # no conflict: the option runs are set aside
    mix = data.cells[data.cells["defense"] == "mixup-ssat"]
    assert len(mix) == 1 and mix.iloc[0]["result_key"] == "r-mix-2.0"
    assert sorted(data.option_runs["result_key"]) == ["r-mix-0.5", "r-mix-4.0"]
    rows = figures.mixup_sweep(data)
    assert [r["mixup_ratio"] for r in rows if r["series"] == "mixup-ssat"] == [0.5, 2.0, 4.0]
    assert {r["series"] for r in rows} == {"mixup-ssat", "original", "standard-at", "ssat"}
    paths = figures.fig_mixup(data, tmp_path)
    assert [p.name for p in paths] == ["fig_mixup.png", "fig_mixup.csv"]
    assert (tmp_path / "fig_mixup.csv").read_text().count("\n") == 1 + 3 + 3


def test_bench_tables_logs_its_files_as_a_tables_run_and_splits_as_inputs(smoke_store, tmp_path):
    out = tmp_path / "t"
    assert main(["tables", "--out", str(out), "--tracking-uri", smoke_store, "--preset", "smoke", "--bootstrap", "20",
                 "--allow-dirty", "--allow-mixed"]) == 0
    c = store.client(smoke_store)
    exp = c.get_experiment_by_name(store.experiment_name("tiny-tracking"))
    runs = c.search_runs([exp.experiment_id], "tags.`trajrobust.kind` = 'tables'")
    assert len(runs) == 1
    names = {f.path for f in c.list_artifacts(runs[0].info.run_id)}
    assert {"table2.md", "meta.json", "leaderboard.html"} <= names and "runs" not in names


def test_weights_a_cell_loaded_from_the_cache_come_from_the_cache(smoke_store, tmp_path, monkeypatch):
    """A cell whose model was trained by an earlier run (logged elsewhere) logged no weights: its
    store falls back to the cache's file of that model key, the bits the cell evaluated."""
    from trajrobust import cachepaths
    from trajrobust.store.source import StoreSource

    source = StoreSource(smoke_store)
    key = str(source.cells(None)["model_key"].iloc[0])
    monkeypatch.setenv("TRAJROBUST_CACHE", str(tmp_path))
    assert source.weights_bytes(key) is None
    path = cachepaths.model_weights(tmp_path, key)
    path.parent.mkdir(parents=True)
    path.write_bytes(b"weights")
    assert source.weights_bytes(key) == b"weights"
