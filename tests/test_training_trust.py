"""Training a leaderboard can trust: a stage worse than constant velocity fails the run, a stage's
model key holds only the fields it reads, and the train-time attack logs what it did."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from trajrobust import kernels
from trajrobust.api import Model, Prediction
from trajrobust.registry import MODELS
from trajrobust.runkey import run_key
from trajrobust.runner import RunConfig, Runner
from trajrobust.train import DivergedStageError

ROOT = Path(__file__).resolve().parents[1]
#: a quick-preset run small enough for a test: the guard is the preset's, the sizes are not
TINY = ["sizes.train=64", "sizes.val=16", "sizes.test=16", "train.epochs=1"]


class StandsStill(Model):
    """Predicts that the car stands still (its last observed position): it cannot learn."""

    name = "stands-still-test-model"
    code_version = "stands-still-1"

    def __init__(self, cfg, t_hist, t_fut):
        super().__init__()
        self.k, self.t_fut = cfg.num_modes, t_fut
        self.w = torch.nn.Parameter(torch.zeros(1))  # a parameter, so the trainer has a gradient

    def forward(self, batch, hist=None):
        hist = batch.hist if hist is None else hist
        b = hist.shape[0]
        traj = hist[:, -1][:, None, None].expand(b, self.k, self.t_fut, 2) + 0.0 * self.w
        return Prediction(traj=traj, scores=torch.zeros(b, self.k, dtype=traj.dtype) + self.w)


def _runner(tmp_path: Path, **kw) -> Runner:
    return Runner(RunConfig(progress=False, cache_dir=tmp_path / "cache", **kw))


def test_a_predictor_that_cannot_learn_fails_naming_constant_velocity(tmp_path):
    MODELS.add(StandsStill.name, StandsStill)
    r = _runner(tmp_path, preset="quick", model=StandsStill.name, defense="original", test_attacks=[],
                overrides=TINY)
    with pytest.raises(DivergedStageError, match=r"'benign'.*worse than constant velocity's") as err:
        r.run()
    assert "x):" in str(err.value) and "--set train.epochs" in str(err.value)
    key = run_key(r.spec("original", "none"), "model")
    assert not (tmp_path / "cache" / "models" / key / "model.safetensors").exists()  # nothing cached as done
    assert not (tmp_path / "cache" / "models" / key / "benign" / "final.safetensors").exists()
    with pytest.raises(DivergedStageError):  # resumed after its last epoch: judged again, not published
        _runner(tmp_path, preset="quick", model=StandsStill.name, defense="original", test_attacks=[],
                overrides=TINY).run()


PLUGIN_RUN = """
import sys
sys.path.insert(0, sys.argv[1])
from test_training_trust import StandsStill
from trajrobust.registry import MODELS
from trajrobust.cli import main
MODELS.add(StandsStill.name, StandsStill)
sys.exit(main(sys.argv[2:]))
"""


def test_bench_run_quick_fails_with_an_error_not_rc_0(tmp_path):
    sets = [a for s in TINY for a in ("--set", s)]
    out = subprocess.run([sys.executable, "-c", PLUGIN_RUN, str(Path(__file__).parent), "run", "--preset", "quick",
                          "--model", StandsStill.name, "--defense", "original", "--test-attack", "none", "--quiet",
                          "--no-track", "--cache-dir", str(tmp_path / "cache"), *sets],
                         capture_output=True, text=True, timeout=600, cwd=tmp_path)
    assert out.returncode != 0
    assert "worse than constant velocity" in out.stderr, out.stderr[-2000:]


def test_smoke_opts_out_of_the_guard_and_says_so():
    from trajrobust.presets import get_preset

    assert get_preset("smoke").beat_constant_velocity is False
    assert all(get_preset(p).beat_constant_velocity for p in ("quick", "real", "paper"))
    assert "beat_constant_velocity" not in get_preset("quick").to_json()  # the default stays out of every spec


def test_every_stage_logs_constant_velocity_beside_its_validation_ade(tmp_path):
    r = _runner(tmp_path, preset="smoke", defense="standard-at", test_attacks=[])
    r.run("standard-at", "ade", [])
    stages = {row["stage"] for row in r.epoch_log}  # every stage this run trained, Original's too
    assert {"benign", "standard-at-ade"} <= stages
    for row in r.epoch_log:
        assert 0 < row["val_cv_ade"] < 100 and row["val_ade"] > 0
    adv = [row for row in r.epoch_log if row["stage"] == "standard-at-ade"]
    # what the train-time attack did to the batch, beside its success share
    for row in adv:
        assert row["train_attack_added_ade_m"] == row["train_attack_added_ade_m"]  # finite, logged
        assert row["train_attack_objective_gain"] > 0  # PGD moved its own objective the way it attacks


# -- keys by what trains a stage ------------------------------------------------------------------

def _keys(tmp_path: Path, overrides: list[str]) -> dict[str, str]:
    r = _runner(tmp_path, preset="smoke", overrides=overrides)
    return {d: run_key(r.spec(d, "ade"), "model") for d in
            ("original", "ssat-benign", "test-smoothing", "train-smoothing", "standard-at", "ssat", "heuristic-aug")}


def test_adversarial_stage_fields_never_change_original_or_the_aae_stage(tmp_path):
    base = _keys(tmp_path, [])
    for field in ("train.adv_epochs=4", "train.finetune_lr_scale=4", "train.finetune_lr_scale=0.25"):
        keys = _keys(tmp_path, [field])
        for d in ("original", "ssat-benign", "test-smoothing", "train-smoothing"):
            assert keys[d] == base[d], (field, d)
        if field != "train.finetune_lr_scale=0.25":  # smoke's own value: no change at all
            for d in ("standard-at", "ssat", "heuristic-aug"):
                assert keys[d] != base[d], (field, d)
    # a field the benign stage reads changes every key; one only the AAE stage reads, the SSAT family's
    epochs = _keys(tmp_path, ["train.epochs=3"])
    assert all(epochs[d] != base[d] for d in base)
    aae = _keys(tmp_path, ["train.aae_benign_epochs=2"])
    assert aae["original"] == base["original"] and aae["standard-at"] != base["standard-at"]
    assert aae["ssat-benign"] != base["ssat-benign"] and aae["ssat"] != base["ssat"]


@pytest.mark.skipif(not kernels.state()["pinned"], reason="this process does not run the pinned AVX2 kernels "
                    "(an emulated or non-AVX2 CPU): its keys are apart by design (docs/DETERMINISM.md)")
def test_keys_of_untouched_stages_are_the_committed_ones(tmp_path):
    """Original's and Standard AT's keys of the committed smoke cards, computed by today's code."""
    cards = ROOT / "results" / "smoke" / "leaderboard" / "synthetic" / "smoke"
    r = _runner(tmp_path, preset="smoke")
    for defense in ("original", "standard-at", "test-smoothing"):
        for m in json.loads((cards / f"{defense}.json").read_text())["card"]["models"]:
            assert run_key(r.spec(defense, m["train_attack"]), "model") == m["model_key"], (defense, m)


def test_an_adversarial_budget_reuses_the_cached_original(tmp_path):
    first = _runner(tmp_path, preset="smoke", defense="standard-at", test_attacks=[])
    first.run("standard-at", "ade", [])
    original_key = run_key(first.spec("original", "none"), "model")
    again = _runner(tmp_path, preset="smoke", defense="standard-at", test_attacks=[], overrides=["train.adv_epochs=2"])
    res = again.run("standard-at", "ade", [])
    assert original_key not in res.trained_weights  # loaded from the cache, not trained again
    assert res.model_key in res.trained_weights and res.model_key != run_key(first.spec("standard-at", "ade"), "model")


def test_a_model_cached_without_the_guard_is_judged_when_it_is_used(tmp_path):
    """The guard is not keyed: a run that opted out may cache a model under the publishable key,
    so every model a guarded run uses is judged again on validation, cached or not."""
    MODELS.add(StandsStill.name, StandsStill)
    kw = dict(preset="quick", model=StandsStill.name, defense="original", test_attacks=[])
    _runner(tmp_path, **kw, overrides=TINY + ["beat_constant_velocity=false"]).run()  # cached, unjudged
    r = _runner(tmp_path, **kw, overrides=TINY)
    assert run_key(r.spec("original", "none"), "model") == run_key(
        _runner(tmp_path, **kw, overrides=TINY + ["beat_constant_velocity=false"]).spec("original", "none"), "model")
    with pytest.raises(DivergedStageError, match="the cached model .* is not used"):
        r.run()


def test_a_split_without_futures_is_said_not_judged_and_a_zero_bar_still_fails():
    from trajrobust.presets import get_preset
    from trajrobust.train import check_beats_cv

    said = []
    check_beats_cv(get_preset("quick"), "benign", {"val_ade": float("nan"), "val_cv_ade": float("nan"), "val_n": 0},
                   warn=said.append)
    assert said and "no validation scenario has a future" in said[0]
    with pytest.raises(DivergedStageError, match="constant velocity is exact here"):
        check_beats_cv(get_preset("quick"), "benign", {"val_ade": 0.5, "val_cv_ade": 0.0, "val_n": 3})
    check_beats_cv(get_preset("smoke"), "benign", {"val_ade": 9.0, "val_cv_ade": 1.0, "val_n": 3})  # opted out


def test_train_fields_are_not_inherited_by_a_subclass_that_does_not_declare_them():
    from trajrobust.defenses.original import Original
    from trajrobust.presets import BENIGN_TRAIN_FIELDS

    class LongerOriginal(Original):  # a plugin adding a stage that reads, say, adv_epochs
        name = "longer-original-test"

    class DeclaredOriginal(Original):
        name = "declared-original-test"
        train_fields = BENIGN_TRAIN_FIELDS

    assert Original.train_fields == BENIGN_TRAIN_FIELDS
    assert LongerOriginal.train_fields is None and DeclaredOriginal.train_fields == BENIGN_TRAIN_FIELDS


def test_no_preset_gains_a_train_field_in_its_key_and_a_bad_top1_weight_fails_at_once():
    from trajrobust.presets import BUILTIN_PRESETS, get_preset

    for name in BUILTIN_PRESETS:  # aae_lr_scale equals each preset's finetune_lr_scale: keys as before
        assert "aae_lr_scale" not in get_preset(name).to_json()["train"], name
        assert get_preset(name).train.aae_lr == get_preset(name).train.finetune_lr, name
    from trajrobust.defenses.ssat_benign import SSATBenign

    for bad in (-1, float("inf"), True, "abc"):
        with pytest.raises(ValueError, match="top1_weight must be a finite number >= 0"):
            SSATBenign(top1_weight=bad)
    assert SSATBenign(top1_weight=1).config()["top1_weight"] == 1.0 == SSATBenign().config()["top1_weight"]


@pytest.mark.slow
def test_a_result_is_of_the_preset_as_asked_while_its_model_is_shared(tmp_path):
    """Original's model is reused under an adversarial-stage override, but its result (a cell of the
    override's tables) is its own; a cell made without the guard never stands for one made with it."""
    plain, over = _runner(tmp_path, preset="smoke"), _runner(tmp_path, preset="smoke", overrides=["train.adv_epochs=3"])
    a, b = plain.spec("original", "none"), over.spec("original", "none")
    assert run_key(a, "model") == run_key(b, "model") and run_key(a, "result", "ade") != run_key(b, "result", "ade")
    for preset, flip in (("smoke", "true"), ("quick", "false")):
        base = _runner(tmp_path, preset=preset).spec("original", "none")
        other = _runner(tmp_path, preset=preset, overrides=[f"beat_constant_velocity={flip}"]).spec("original", "none")
        assert run_key(base, "model") == run_key(other, "model"), preset
        assert run_key(base, "result", "ade") != run_key(other, "result", "ade"), preset
