"""A corrupt cached model is moved aside and retrained; non-finite training stops with a message."""

from __future__ import annotations

import pytest
import torch

from trajrobust.checkpoint import CorruptCheckpoint, load_or_discard, load_weights, save_weights


def _model() -> torch.nn.Module:
    torch.manual_seed(0)
    return torch.nn.Sequential(torch.nn.Linear(4, 3), torch.nn.Tanh(), torch.nn.Linear(3, 2))


def test_truncated_garbled_and_non_finite_weights_are_named_as_corrupt(tmp_path):
    good = tmp_path / "model.safetensors"
    save_weights(_model(), good)
    data = good.read_bytes()
    (tmp_path / "cut.safetensors").write_bytes(data[: len(data) // 2])
    with pytest.raises(CorruptCheckpoint, match="cut.safetensors: unreadable"):
        load_weights(_model(), tmp_path / "cut.safetensors")
    nan = _model()
    with torch.no_grad():
        nan[0].weight[0, 0] = float("nan")  # what a flipped exponent bit does
    save_weights(nan, tmp_path / "nan.safetensors")
    with pytest.raises(CorruptCheckpoint, match="non-finite values in 1 tensor"):
        load_weights(_model(), tmp_path / "nan.safetensors")
    with pytest.raises(CorruptCheckpoint, match="not this model's weights"):
        load_weights(torch.nn.Linear(4, 9), good)


def test_load_or_discard_moves_a_corrupt_file_aside(tmp_path):
    path = tmp_path / "model.safetensors"
    save_weights(_model(), path)
    path.write_bytes(path.read_bytes()[:100])
    seen = []
    assert load_or_discard(_model(), path, warn=seen.append) is False
    assert not path.exists() and (tmp_path / "model.safetensors.corrupt").exists()
    assert "training it again" in seen[0]
    save_weights(_model(), path)
    m = torch.nn.Sequential(torch.nn.Linear(4, 3), torch.nn.Tanh(), torch.nn.Linear(3, 2))
    assert load_or_discard(m, path) is True and torch.equal(m[0].weight, _model()[0].weight)


def test_bench_run_rebuilds_a_truncated_cached_model(tmp_path, capsys):
    from trajrobust.cli import main

    args = ["run", "--preset", "smoke", "--defense", "original", "--test-attack", "none", "--no-track", "--quiet",
            "--cache-dir", str(tmp_path)]
    assert main(args) == 0
    first = capsys.readouterr().out
    (final,) = list((tmp_path / "models").glob("*/model.safetensors"))
    final.write_bytes(final.read_bytes()[:64])
    assert main(args) == 0
    out = capsys.readouterr()
    assert "training it again" in out.err + out.out
    ade = [line for line in first.splitlines() if "ADE" in line]
    assert ade and ade == [line for line in out.out.splitlines() if "ADE" in line]  # the same model again


def test_a_non_finite_loss_stops_training_naming_stage_and_epoch(tmp_path):
    from trajrobust.api import ScenarioSet
    from trajrobust.attacks.contract import CONTRACT_LIMITS, contract_scenarios
    from trajrobust.presets import SMOKE
    from trajrobust.train import FitContext, fit_stage

    data = ScenarioSet(dataset="contract", split="train", scenarios=contract_scenarios(8), limits=CONTRACT_LIMITS,
                       dt_s=0.1, t_hist=20, t_fut=30, has_map=True)
    ctx = FitContext(preset=SMOKE, train_set=data, val_set=data, device=torch.device("cpu"), seed=0,
                     work_dir=tmp_path, build_model=_model, benign_model=_model, progress=False)
    model = _model()

    def step(m, batch, epoch):
        x = m(batch.hist[:, -1, :2].repeat(1, 2).float()).sum()
        return {"total": x * (float("nan") if epoch == 1 else 1.0)}

    with pytest.raises(RuntimeError, match=r"stage 'demo', epoch 2/3, batch 1: the loss is nan"):
        fit_stage(ctx, model, "demo", step, epochs=3, lr=1e-3)
    assert not (tmp_path / "demo" / "final.safetensors").exists()


def test_a_truncated_dataset_cache_entry_is_rebuilt(tmp_path):
    from trajrobust.api import DatasetOptions
    from trajrobust.datasets.cache import cache_paths, load_split

    opts = DatasetOptions(seed=0, sizes={"train": 8, "val": 4, "test": 4}, cache_dir=tmp_path)
    first = load_split("synthetic", "test", opts)
    npz, _, _ = cache_paths("synthetic", "test", opts)
    npz.write_bytes(npz.read_bytes()[:200])
    with pytest.warns(RuntimeWarning, match="is unreadable .* rebuilding it"):
        again = load_split("synthetic", "test", opts)
    assert [s.scenario_id for s in again.scenarios] == [s.scenario_id for s in first.scenarios]
    assert npz.with_name(npz.name + ".corrupt").exists() and npz.exists()


def test_a_same_size_bit_flip_is_caught_by_the_recorded_sha256(tmp_path):
    path = tmp_path / "model.safetensors"
    save_weights(_model(), path, {"model_key": "k"})
    data = bytearray(path.read_bytes())
    data[-3] ^= 0x01  # a low mantissa bit of the last weight: still finite, still loads
    path.write_bytes(bytes(data))
    with pytest.raises(CorruptCheckpoint, match="sha256 differs"):
        load_weights(_model(), path)


def test_a_run_with_non_finite_benign_results_is_failed_not_finished(tmp_path, monkeypatch, capsys):
    from trajrobust import runner as R
    from trajrobust.cli import main
    from trajrobust import store

    real = R.evaluate_benign

    def nan_benign(*a, **kw):  # what a broken model or absurd data produce
        rec = real(*a, **kw)
        rec.loc[rec.index[:2], "ade"] = float("nan")
        return rec

    monkeypatch.setattr(R, "evaluate_benign", nan_benign)
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    args = ["run", "--preset", "smoke", "--defense", "original", "--test-attack", "none", "--quiet",
            "--cache-dir", str(tmp_path / "cache"), "--tracking-uri", uri]
    assert main(args) == 2
    assert "benign ADE is not finite on 2 of" in capsys.readouterr().err
    runs = store.kind_frame(uri, "cell")
    assert list(runs["status"]) == ["FAILED"]  # never FINISHED, so a matrix would run it again
