"""`bench run` end to end on small roots of real-format fixture files (issue 6, item 5)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

import fixtures_real as fx
from trajrobust.cli import main

pytestmark = pytest.mark.slow  # bench run end to end on every real-data adapter (CI runs it)

def _av2_root(root: Path) -> Path:
    fx.write_av2_root(root, "train", 12, seed=1)
    fx.write_av2_root(root, "val", 8, seed=2)
    return root


def _av1_root(root: Path) -> Path:
    rng = np.random.default_rng(3)
    for split, n in (("train", 12), ("val", 8)):
        for i in range(n):
            fx.write_av1_scenario(root / split / "data" / f"{1000 + i}.csv", rng)
    return root


def _apollo_root(root: Path) -> Path:
    rng = np.random.default_rng(4)
    for i in range(40):  # the split is by file name hash: enough files land in every split
        fx.write_apollo_txt(root / "prediction_train" / f"result_{9000 + i}_1_frame.txt", fx.apollo_rows(rng))
    return root


@pytest.mark.parametrize("dataset,make", [("argoverse2", _av2_root), ("argoverse1", _av1_root),
                                          ("apolloscape", _apollo_root)])
def test_bench_run_on_fixture_roots(tmp_path, capsys, dataset, make):
    root = make(tmp_path / "root")
    rc = main(["run", "--dataset", dataset, "--root", str(root), "--defense", "original", "--test-attack", "all",
               "--preset", "smoke", "--cache-dir", str(tmp_path / "cache"), "--no-track", "--quiet",
               # a fixture's few training tracks give limits most of its test traces break (the
               # default rule leaves those out): raise them per scenario so the pipeline is attacked
               "--set", "eval_attack.over_limits=raise", "--export", str(tmp_path / "exp")])
    out = capsys.readouterr()
    assert rc == 0, out.err
    assert f"dataset={dataset}" in out.out and "Attacked" in out.out and "over_limits='raise'" in out.out
    z = np.load(tmp_path / "exp" / "lateral.npz", allow_pickle=False)
    assert len(z["scenario_id"]) > 0
    assert np.linalg.norm(z["adv_hist"] - z["hist"], axis=-1).max() <= 1.0 + 1e-6
