"""Fuzzed cards, replay files and run exports (Hypothesis): each either reads as a valid input or
fails with one ValueError line naming its file, never a traceback of another kind."""

from __future__ import annotations

import hashlib
import json
import shutil
import sys
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

sys.path.insert(0, str(Path(__file__).parent))
from test_faults import EDITS, FUZZ, corrupt  # noqa: E402

from trajrobust.replay import load_replay  # noqa: E402
from trajrobust.report.cards import read_card  # noqa: E402
from trajrobust.store.source import ExportSource  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
SMOKE = ROOT / "results" / "smoke"
CARD = next(iter(sorted(p for p in (SMOKE / "leaderboard").rglob("*.json") if not p.name.endswith(".verified.json"))), None)
needs_smoke = pytest.mark.skipif(CARD is None, reason="needs the committed smoke results")


def one_line_naming(exc: BaseException, path: Path) -> None:
    assert isinstance(exc, ValueError), f"{type(exc).__name__}: {exc}"
    assert str(path) in str(exc) and "\n" not in str(exc), str(exc)


@needs_smoke
@FUZZ
@given(edits=EDITS)
def test_fuzzed_card(tmp_path_factory, edits):
    path = tmp_path_factory.mktemp("card") / "entry.json"
    path.write_bytes(corrupt(CARD.read_bytes(), edits))
    try:
        card = read_card(path)
    except Exception as exc:  # noqa: BLE001 (the kind is the assertion)
        one_line_naming(exc, path)
        return
    assert isinstance(card, dict) and "card" in card


@pytest.fixture(scope="module")
def replay_bytes(tmp_path_factory):
    path = tmp_path_factory.mktemp("replay") / "ade.npz"
    hist = np.cumsum(np.ones((4, 20, 2)), axis=1)
    np.savez(path, scenario_id=np.array([f"s{i}" for i in range(4)]), hist=hist, adv_hist=hist + 0.1)
    return path.read_bytes()


@FUZZ
@given(edits=EDITS)
def test_fuzzed_replay_file(tmp_path_factory, replay_bytes, edits):
    path = tmp_path_factory.mktemp("replay") / "ade.npz"
    path.write_bytes(corrupt(replay_bytes, edits))
    try:
        arrays = load_replay(path)
    except Exception as exc:  # noqa: BLE001
        one_line_naming(exc, path)
        return
    assert np.isfinite(arrays["adv_hist"]).all() and arrays["hist"].shape == arrays["adv_hist"].shape


@needs_smoke
@FUZZ
@given(edits=EDITS, target=st.sampled_from(["configs.json", "matrix_runs.json", "manifest.json", "runs.parquet",
                                             "records-0.parquet", "exports.npz"]),
       rehash=st.booleans())
def test_fuzzed_run_export(tmp_path_factory, edits, target, rehash):
    """A damaged export file, its hash recomputed or not: open it and read every part a table reads."""
    folder = tmp_path_factory.mktemp("export") / "runs"
    shutil.copytree(SMOKE / "runs", folder)
    path = folder / target
    path.write_bytes(corrupt(path.read_bytes(), edits))
    if rehash and target != "manifest.json":
        m = json.loads((folder / "manifest.json").read_text())
        m["files"] = {n: hashlib.sha256((folder / n).read_bytes()).hexdigest() for n in m["files"]}
        (folder / "manifest.json").write_text(json.dumps(m))
    try:
        source = ExportSource(folder)
        cells = source.cells(None)
        source.matrix_runs(None, "smoke")
        for run in cells["run_id"][:3]:
            source.records(str(run))
            source.export(str(run), "ade")
    except Exception as exc:  # noqa: BLE001
        assert isinstance(exc, (ValueError, FileNotFoundError)), f"{type(exc).__name__}: {exc}"
        assert str(folder) in str(exc) and "\n" not in str(exc), str(exc)
