"""`bench run --replay DIR`: exported perturbations replayed on a model (the transfer check)."""

from __future__ import annotations

import numpy as np
import pytest

from trajrobust.evaluate import summarise_attack
from trajrobust.export import write_exports
from trajrobust.predictor import DefendedPredictor
from trajrobust.registry import ATTACKS
from trajrobust.replay import load_replay, replay_attack
from trajrobust.runner import RunConfig, Runner


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("replay")
    runner = Runner(RunConfig(preset="smoke", test_attacks=["lateral"], cache_dir=tmp / "cache", progress=False))
    result = runner.run()
    write_exports(result, tmp / "exp")
    return runner, result, tmp


def _replay(runner, arrays, attack="lateral"):
    pred = DefendedPredictor(runner.model("original", "none"), runner.defense("original"))
    return replay_attack(pred, runner.split("test"), arrays, ATTACKS.get(attack)(),
                         batch_size=runner.preset.eval_batch_size, num_scales=runner.preset.model.num_scales,
                         device=runner.device)


def test_replaying_a_models_own_attack_on_it_reproduces_the_white_box_numbers(exported):
    runner, result, tmp = exported
    rep = _replay(runner, load_replay(tmp / "exp" / "lateral.npz"))
    mine = summarise_attack(rep.records, "lateral", rep.seconds)
    for k in ("lateral_adv", "ade_adv", "lateral_benign", "success_rate", "effective_deviation_m"):
        assert mine[k] == pytest.approx(result.attacks["lateral"][k], abs=1e-5), k
    assert (rep.records["attack"] == "replay:lateral").all()


def test_perturbations_from_other_inputs_are_refused_naming_file_and_scenario(exported, tmp_path):
    runner, _, tmp = exported
    arrays = load_replay(tmp / "exp" / "lateral.npz")
    moved = {**arrays, "hist": arrays["hist"] + 0.5}
    with pytest.raises(ValueError, match="benign history differs"):
        _replay(runner, moved)
    renamed = {**arrays, "scenario_id": np.array(["nowhere-1"] + list(arrays["scenario_id"][1:]))}
    with pytest.raises(ValueError, match="nowhere-1.*not in this run's test split"):
        _replay(runner, renamed)
    np.savez(tmp_path / "bad.npz", scenario_id=arrays["scenario_id"], hist=arrays["hist"])
    with pytest.raises(ValueError, match="bad.npz: missing array.*adv_hist"):
        load_replay(tmp_path / "bad.npz")
    np.savez(tmp_path / "obj.npz", scenario_id=np.array([{"a": 1}], dtype=object), hist=arrays["hist"][:1],
             adv_hist=arrays["adv_hist"][:1])
    with pytest.raises(ValueError, match="obj.npz: not a bench run --export file"):
        load_replay(tmp_path / "obj.npz")  # object arrays would need a pickle: never loaded


def test_bench_run_replay_prints_the_transfer_table(exported, capsys):
    from trajrobust.cli import main

    runner, _, tmp = exported
    assert main(["run", "--preset", "smoke", "--model", "trajectron", "--test-attack", "lateral", "--replay",
                 str(tmp / "exp"), "--cache-dir", str(tmp / "cache"), "--no-track", "--quiet"]) == 0
    out = capsys.readouterr().out
    assert "Replayed perturbations" in out and "model=trajectron" in out
    line = next(ln for ln in out.splitlines() if ln.startswith("lateral ") and "/" in ln and "white" not in ln)
    assert len(line.split()) >= 5
