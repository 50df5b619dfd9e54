"""`bench transfer` -> a transfer run in the store -> `bench tables` writes table_transfer.md/.csv,
exports it, and rebuilds it from the export; a run on other models is left out, and said so."""

from __future__ import annotations

import json

import _tracking_fixture
import pytest

from trajrobust.cli import main
from trajrobust.report.compare import compare_exact
from trajrobust.store.schema import TRANSFER_ROW_FIELDS


@pytest.fixture(scope="module")
def published(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("transfer")
    uri = _tracking_fixture.fresh_store(tmp)
    common = ["--preset", "smoke", "--cache-dir", str(tmp / "cache"), "--tracking-uri", uri, "--quiet"]
    assert main(["matrix", "--models", "lanegcn,trajectron", "--defenses", "original", "--seeds", "0",
                 "--executor", "sequential", *common]) == 0
    assert main(["transfer", "--seed", "0", *common]) == 0
    out = tmp / "out"
    assert main(["tables", "--out", str(out), "--preset", "smoke", "--bootstrap", "20", "--allow-dirty",
                 "--tracking-uri", uri, "--export-runs"]) == 0
    return tmp, uri, out


def test_the_transfer_table_is_written_from_the_store_with_every_pair_and_attack(published):
    _, _, out = published
    md = (out / "table_transfer.md").read_text()
    assert "| 0 | LaneGCN | Trajectron++ | " in md and "| 0 | Trajectron++ | LaneGCN | " in md
    rows = (out / "table_transfer.csv").read_text().splitlines()
    assert rows[0] == ",".join(["dataset", "preset", "seed", *TRANSFER_ROW_FIELDS])
    body = [r.split(",") for r in rows[1:]]
    assert len(body) == 2 * 3  # two ordered pairs x the paper's three attacks
    assert {(r[3], r[4]) for r in body} == {("lanegcn", "trajectron"), ("trajectron", "lanegcn")}
    assert {r[5] for r in body} == {"ade", "lateral", "longitudinal"}
    for r in body:  # the target's own white-box ADE attack raises its ADE
        if r[5] == "ade":
            assert float(r[10]) > float(r[8])
    assert "table_transfer.md" in json.loads((out / "meta.json").read_text())["files"]


def test_the_export_carries_the_transfer_and_rebuilds_it_byte_for_byte(published, tmp_path):
    _, _, out = published
    manifest = json.loads((out / "runs" / "manifest.json").read_text())
    assert "transfers.json" in manifest["files"]
    assert main(["tables", "--from", str(out / "runs"), "--out", str(tmp_path / "q"), "--preset", "smoke",
                 "--bootstrap", "20", "--allow-dirty"]) == 0
    assert (tmp_path / "q" / "table_transfer.md").exists()
    assert compare_exact(out, tmp_path / "q") == []


def test_a_doctored_transfer_in_an_export_is_refused_naming_the_row(published, tmp_path):
    import hashlib
    import shutil

    from trajrobust.store.source import ExportSource

    _, _, out = published
    bad = tmp_path / "runs"
    shutil.copytree(out / "runs", bad)
    docs = json.loads((bad / "transfers.json").read_text())
    docs[0]["doc"]["rows"][1]["replayed"] = "a lot"
    (bad / "transfers.json").write_text(json.dumps(docs))
    m = json.loads((bad / "manifest.json").read_text())
    m["files"]["transfers.json"] = hashlib.sha256((bad / "transfers.json").read_bytes()).hexdigest()
    (bad / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(ValueError, match=r"transfers\.json: entry 0, row 1: replayed must be finite numbers"):
        ExportSource(bad).transfers(None, "smoke")


def test_a_transfer_of_other_models_is_left_out_and_counted(published, tmp_path):
    from trajrobust import store

    _, uri, _ = published
    doc = json.loads(json.dumps(store.load_transfer_documents(uri, None, "smoke")[0]["doc"]))
    doc["model_keys"]["lanegcn"] = "0" * 16  # a model that is not one of the report's cells
    params = {"dataset": "synthetic", "preset": "smoke", "seed": "1", "models": "lanegcn,trajectron"}
    run_id = store.start_transfer_run(uri, params)
    store.finish_transfer_run(uri, run_id, params, doc)
    out = tmp_path / "out"
    assert main(["tables", "--out", str(out), "--preset", "smoke", "--bootstrap", "20", "--allow-dirty",
                 "--tracking-uri", uri, "--no-track"]) == 0
    md = (out / "table_transfer.md").read_text()
    assert "1 transfer run(s) of this preset left out" in md
    assert not any(line.startswith("| 1 |") for line in md.splitlines())


def test_bench_transfer_refuses_one_predictor_and_another_defense(published, capsys):
    tmp, uri, _ = published
    common = ["--preset", "smoke", "--cache-dir", str(tmp / "cache"), "--tracking-uri", uri, "--quiet"]
    assert main(["transfer", "--models", "lanegcn", *common]) != 0
    assert "two predictors or more" in capsys.readouterr().err
    assert main(["transfer", "--defense", "ssat", *common]) != 0
    assert "original model only" in capsys.readouterr().err
