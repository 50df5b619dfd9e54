"""Predictors as plugins: the contract suite on every registered model, the Trajectron++-style
model through the defenses, and a third-party model installed from its own distribution."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from trajrobust.api import Model, Prediction
from trajrobust.model.contract import check_model
from trajrobust.defenses.ssat_network import ssat_network
from trajrobust.model.factory import build_predictor
from trajrobust.presets import ModelConfig
from trajrobust.registry import MODELS

PLUGINS = Path(__file__).resolve().parent / "plugins"


@pytest.mark.parametrize("name", ["lanegcn", "trajectron"])
def test_every_built_in_model_passes_the_contract(name):
    assert check_model(name) == name


class _Constant(Model):
    """Ignores its input: the contract must catch it."""

    name = "constant-test-model"

    def __init__(self, cfg, t_hist, t_fut):
        super().__init__()
        self.k, self.t_fut = cfg.num_modes, t_fut
        self.w = torch.nn.Parameter(torch.zeros(1))

    def forward(self, batch, hist=None):
        b = batch.hist.shape[0]
        traj = batch.hist[:, -1:, None].expand(b, self.k, self.t_fut, 2) + self.w
        return Prediction(traj=traj, scores=torch.zeros(b, self.k, dtype=traj.dtype))


def test_the_contract_catches_a_model_that_ignores_hist():
    with pytest.raises(AssertionError, match="ignores the `hist` argument"):
        check_model(_Constant)


def test_ssat_refuses_a_model_without_a_feature_tensor_naming_it():
    MODELS.add("constant-test-model", _Constant)
    with pytest.raises(ValueError, match="'constant-test-model'.*declares no feature tensor"):
        ssat_network(build_predictor(ModelConfig(), 20, 30, "constant-test-model"), ModelConfig(), 20, 30)
    assert isinstance(build_predictor(ModelConfig(), 20, 30, "constant-test-model"), _Constant)


def test_trajectron_runs_every_kind_of_defense_and_keys_its_models_apart(tmp_path):
    from trajrobust.runkey import run_key
    from trajrobust.runner import RunConfig, Runner

    def runner(model: str) -> Runner:
        return Runner(RunConfig(preset="smoke", model=model, test_attacks=["lateral"], cache_dir=tmp_path,
                                progress=False))

    tr, lg = runner("trajectron"), runner("lanegcn")
    for defense, ta in (("original", "none"), ("standard-at", "ade"), ("ssat", "ade")):
        assert run_key(tr.spec(defense, ta), "model") != run_key(lg.spec(defense, ta), "model")
    assert tr.spec("original", "none").model_code_version == "trajectron-1"
    res = tr.run("standard-at", "ade", ["lateral"])
    assert res.benign["all"]["ade"] > 0 and res.attacks["lateral"]["lateral_adv"] > res.attacks["lateral"]["lateral_benign"]
    ssat = tr.model("ssat", "ade")
    assert type(ssat.extractor).__name__ == "Trajectron"  # SSAT's head sits on Trajectron++'s context vector
    assert ssat.encoder[0].linear.in_features == ssat.extractor.feature_dim


def _install(tmp_path: Path, *names: str) -> dict[str, str]:
    site = tmp_path / "site-packages"
    for name in names:
        src = tmp_path / "src" / name  # a copy: pip's build folder must not land in the repository
        shutil.copytree(PLUGINS / name, src)
        pip = subprocess.run([sys.executable, "-m", "pip", "install", "--no-deps", "--no-build-isolation", "--quiet",
                              "--target", str(site), str(src)], capture_output=True, text=True, timeout=300)
        assert pip.returncode == 0, pip.stderr[-2000:]
    return {**os.environ, "PYTHONPATH": os.pathsep.join([str(site), os.environ.get("PYTHONPATH", "")])}


@pytest.mark.slow
def test_a_model_plugin_lists_passes_the_contract_and_runs_and_a_broken_one_warns(tmp_path):
    env = _install(tmp_path, "example_model", "broken_model")

    def run(*args: str) -> subprocess.CompletedProcess:
        return subprocess.run([sys.executable, *args], capture_output=True, text=True, env=env, cwd=tmp_path, timeout=600)

    listing = run("-m", "trajrobust.cli", "list", "models")
    assert listing.returncode == 0, listing.stderr[-2000:]
    line = next(ln for ln in listing.stdout.splitlines() if ln.startswith("gru-seq2seq"))
    assert "trajrobust-example-model 0.1.0" in line
    assert "model plugin 'broken'" in listing.stdout + listing.stderr and "trajrobust-broken-model" in listing.stdout
    check = run("-c", "from trajrobust.model.contract import check_model; print(check_model('gru-seq2seq'))")
    assert check.returncode == 0 and check.stdout.strip() == "gru-seq2seq", check.stderr[-2000:]
    out = run("-m", "trajrobust.cli", "run", "--model", "gru-seq2seq", "--defense", "ssat", "--preset", "smoke",
              "--test-attack", "lateral", "--cache-dir", str(tmp_path / "cache"), "--no-track", "--quiet")
    assert out.returncode == 0, out.stderr[-3000:]
    assert "defense=ssat" in out.stdout and "lateral" in out.stdout


@pytest.mark.slow
def test_the_smoke_matrix_with_both_predictors_and_their_tables(tmp_path):
    """``bench matrix --models lanegcn,trajectron`` at smoke: every cell of both grids, Table 1 with a
    row per predictor, and Trajectron++'s own tables and leaderboard folder."""
    import pandas as pd

    from trajrobust.cli import main

    where = ["--tracking-uri", f"sqlite:///{tmp_path / 'm.db'}", "--cache-dir", str(tmp_path / "cache")]
    assert main(["matrix", "--dataset", "synthetic", "--preset", "smoke", "--models", "lanegcn,trajectron",
                 "--quiet", *where]) == 0
    assert main(["tables", "--out", str(tmp_path / "lanegcn"), "--preset", "smoke", "--allow-dirty",
                 "--no-track", "--export-runs", "--ship-weights", "none", *where]) == 0
    # the committed-export path: Table 1's Trajectron++ row comes back from the export alone
    assert main(["tables", "--from", str(tmp_path / "lanegcn" / "runs"), "--out", str(tmp_path / "rebuilt"),
                 "--preset", "smoke", "--allow-dirty"]) == 0
    assert main(["tables", "--out", str(tmp_path / "trajectron"), "--preset", "smoke", "--model", "trajectron",
                 "--allow-dirty", "--no-track", *where]) == 0
    t1 = pd.read_csv(tmp_path / "lanegcn" / "table1.csv")
    assert set(t1["model"]) == {"lanegcn", "trajectron"} and t1["mean"].notna().all()
    assert "| Trajectron++ |" in (tmp_path / "lanegcn" / "table1.md").read_text()
    assert (tmp_path / "rebuilt" / "table1.csv").read_text() == (tmp_path / "lanegcn" / "table1.csv").read_text()
    t2 = pd.read_csv(tmp_path / "trajectron" / "table2.csv")
    assert set(t2["model"]) == {"trajectron"} and t2["mean"].notna().all()
    cards = list((tmp_path / "trajectron" / "leaderboard" / "synthetic" / "smoke-trajectron").glob("*.json"))
    assert len(cards) == 9
    import json

    assert {json.loads(c.read_text())["card"]["predictor"]["name"] for c in cards} == {"trajectron"}


def test_an_audit_counts_only_for_the_model_it_audited():
    """A Trajectron++ audit of a defense must never stand in for LaneGCN's entry of that defense."""
    from trajrobust.store.source import ExportSource
    from trajrobust.report.load import load_report_data

    root = Path(__file__).resolve().parents[1] / "results" / "quick" / "runs"

    class Audited(ExportSource):
        """The committed export with one audit per seed-0 cell, made for the cell's own model."""

        def audits(self, datasets, preset):
            cells = self.cells(datasets)
            cells = cells[(cells["seed"] == 0) & (cells["preset"] == preset)]
            return [{"dataset": r.dataset, "preset": preset, "defense": r.defense, "train_attack": r.train_attack,
                     "seed": 0, "model_key": str(r.model_key)} for r in cells.itertuples()]

    class OtherModelsAudit(Audited):
        def audits(self, datasets, preset):
            out = super().audits(datasets, preset)
            return [{**a, "model_key": "0123456789abcdef"} if a["defense"] == "original" else a for a in out]

    honest = load_report_data(None, preset="quick", source=Audited(root))
    doctored = load_report_data(None, preset="quick", source=OtherModelsAudit(root))
    assert len(honest.audits) == 18  # every seed-0 model of the matrix
    assert len(doctored.audits) == 17 and all(a["defense"] != "original" for a in doctored.audits)
