"""`bench tables --from FOLDER/runs --from SUBMISSION/runs`: a submission's export joins a results
folder's; the folder's own cells win where both have one, and the merged export rebuilds itself."""

from __future__ import annotations

import json

import _tracking_fixture
import pytest
from test_tables import CELLS, DS, fake_result

from trajrobust import store
from trajrobust.cli import main
from trajrobust.report.compare import compare_exact

pytestmark = pytest.mark.slow  # its fixture builds and merges whole exports (CI runs it)

SUBMITTED = "unsup-ssat"
CARDS = ("leaderboard", DS, "smoke")


def _export(tmp, name, cells):
    uri = _tracking_fixture.fresh_store(tmp / name)
    for cell in cells:
        store.log_run(fake_result(*cell), tracking_uri=uri)
    out = tmp / name / "out"
    assert main(["tables", "--out", str(out), "--preset", "smoke", "--bootstrap", "50", "--allow-dirty",
                 "--allow-mixed", "--tracking-uri", uri, "--export-runs", "--ship-weights", "none", "--no-track"]) == 0
    return out


@pytest.fixture(scope="module")
def merged(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("merge")
    folder = _export(tmp, "folder", [c for c in CELLS if c[0] != SUBMITTED])
    # the submitter's own store: their defense, and original run again (the mitigation's reference)
    submission = _export(tmp, "submission", [c for c in CELLS if c[0] in (SUBMITTED, "original")])
    out = tmp / "merged"
    assert main(["tables", "--from", str(folder / "runs"), "--from", str(submission / "runs"), "--out", str(out),
                 "--preset", "smoke", "--bootstrap", "50", "--allow-dirty", "--allow-mixed", "--export-runs"]) == 0
    return folder, submission, out


def _card(folder, defense):
    return json.loads(folder.joinpath(*CARDS, f"{defense}.json").read_text())


def test_the_submission_joins_and_the_folders_own_cells_win(merged):
    folder, submission, out = merged
    assert not folder.joinpath(*CARDS, f"{SUBMITTED}.json").exists()
    mine = _card(out, SUBMITTED)
    assert mine["card"]["run_ids"] == _card(submission, SUBMITTED)["card"]["run_ids"]
    # original's runs are the folder's, not the submission's re-run of them
    assert _card(out, "original")["card"]["run_ids"] == _card(folder, "original")["card"]["run_ids"]
    assert _card(out, "original")["card"]["run_ids"] != _card(submission, "original")["card"]["run_ids"]
    manifest = json.loads((out / "runs" / "manifest.json").read_text())
    assert manifest["runs"] == len(CELLS)


def test_the_merged_folder_rebuilds_from_its_own_export(merged, tmp_path):
    _, _, out = merged
    assert main(["tables", "--from", str(out / "runs"), "--out", str(tmp_path / "again"), "--preset", "smoke",
                 "--bootstrap", "50", "--allow-dirty", "--allow-mixed"]) == 0
    assert compare_exact(out, tmp_path / "again") == []



def test_one_export_given_twice_is_refused(merged, tmp_path, capsys):
    folder, _, _ = merged
    assert main(["tables", "--from", str(folder / "runs"), "--from", str(folder / "runs"), "--out",
                 str(tmp_path / "x"), "--preset", "smoke", "--allow-dirty"]) != 0
    assert "given twice" in capsys.readouterr().err
