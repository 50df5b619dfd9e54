"""scripts/threat_sweep.py's checkpoint: an interrupted sweep keeps its finished points, never mixes options."""

from __future__ import annotations

import importlib.util
import json
from argparse import Namespace
from pathlib import Path

import pytest

SCRIPT = Path(__file__).resolve().parents[1] / "scripts" / "threat_sweep.py"


@pytest.fixture(scope="module")
def sweep():
    spec = importlib.util.spec_from_file_location("threat_sweep", SCRIPT)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def options(sweep, **kw):
    base = dict(dataset="apolloscape", root="/data/ap", preset="quick", seed=0, train_attack="ade")
    return sweep.sweep_options(Namespace(**{**base, **kw}))


ROW = {"sweep": "percentile", "point": "90", "eps_m": 1.0, "lat_jerk_limit": 4.5,
       "original_robust_error": 1.5, "ssat_robust_error": 1.4, "ssat_mitigation_pct": 6.7, "scenarios": 40}


def test_a_new_checkpoint_starts_with_its_options(sweep, tmp_path):
    path = tmp_path / "rows.jsonl"
    assert sweep.load_checkpoint(path, options(sweep)) == {}
    assert json.loads(path.read_text().splitlines()[0]) == options(sweep)


def test_finished_points_are_kept_and_a_cut_last_line_is_run_again(sweep, tmp_path, capsys):
    path = tmp_path / "rows.jsonl"
    path.write_text(json.dumps(options(sweep)) + "\n" + json.dumps(ROW) + "\n" + '{"sweep": "bound", "po')
    done = sweep.load_checkpoint(path, options(sweep))
    assert list(done) == [("percentile", "90")] and done[("percentile", "90")] == ROW
    assert "cut short" in capsys.readouterr().out


def test_a_checkpoint_of_other_options_is_refused(sweep, tmp_path):
    path = tmp_path / "rows.jsonl"
    path.write_text(json.dumps(options(sweep, seed=1)) + "\n" + json.dumps(ROW) + "\n")
    with pytest.raises(SystemExit, match="written by a sweep with options"):
        sweep.load_checkpoint(path, options(sweep))


def test_a_corrupt_middle_line_is_an_error_naming_the_line(sweep, tmp_path):
    path = tmp_path / "rows.jsonl"
    path.write_text(json.dumps(options(sweep)) + "\nnot json\n" + json.dumps(ROW) + "\n")
    with pytest.raises(SystemExit, match="line 2: not JSON"):
        sweep.load_checkpoint(path, options(sweep))
