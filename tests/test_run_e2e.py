"""`bench run` end to end on the synthetic world at the smoke preset: caching, determinism, resume."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from trajrobust.cli import main
from trajrobust.runner import RunConfig, Runner

ROOT = Path(__file__).resolve().parents[1]


def _cfg(tmp: Path, **kw) -> RunConfig:
    base = dict(preset="smoke", cache_dir=tmp / "cache", progress=False, test_attacks=["ade"])
    base.update(kw)
    return RunConfig(**base)


def test_smoke_run_prints_benign_and_attacked_tables(tmp_path, capsys):
    rc = main(["run", "--preset", "smoke", "--test-attack", "ade,lateral", "--cache-dir", str(tmp_path / "c"),
               "--no-track", "--quiet", "--export", str(tmp_path / "exp")])
    out = capsys.readouterr().out
    assert rc == 0
    assert "Benign" in out and "minADE6/cv" in out and "Attacked" in out
    for name in ("ade", "lateral"):
        z = np.load(tmp_path / "exp" / f"{name}.npz", allow_pickle=False)
        assert z["hist"].shape == z["adv_hist"].shape and z["hist"].shape[1:] == (20, 2)
        assert z["fut"].shape[1:] == (30, 2) and z["pred_adv"].shape == z["fut"].shape
        # the bound holds at every frame of every exported scenario
        assert np.linalg.norm(z["adv_hist"] - z["hist"], axis=-1).max() <= 1.0 + 1e-6
        assert z["scenario_id"].dtype.kind == "U" and float(z["dt"]) == pytest.approx(0.1)


def test_unknown_names_list_the_valid_ones(tmp_path, capsys):
    rc = main(["run", "--defense", "nope", "--cache-dir", str(tmp_path), "--no-track"])
    err = capsys.readouterr().err
    assert rc == 2 and "unknown defense 'nope'" in err and "ssat" in err


def test_same_seed_same_numbers_and_models_are_cached(tmp_path):
    a = Runner(_cfg(tmp_path / "a")).run()
    b = Runner(_cfg(tmp_path / "b")).run()
    cols = ["ade", "fde", "lateral", "longitudinal", "min_ade"]
    assert np.array_equal(a.records[cols].to_numpy(), b.records[cols].to_numpy(), equal_nan=True)
    assert a.model_key == b.model_key
    # the cached model is loaded, not retrained, and gives the same numbers
    model_file = tmp_path / "a" / "cache" / "models" / a.model_key / "model.safetensors"
    stamp = model_file.stat().st_mtime_ns
    again = Runner(_cfg(tmp_path / "a", test_attacks=["lateral"])).run()
    assert model_file.stat().st_mtime_ns == stamp
    assert again.benign["all"]["ade"] == a.benign["all"]["ade"]


def test_defenses_that_ignore_the_train_attack_are_keyed_none(tmp_path):
    r = Runner(_cfg(tmp_path))
    assert r.spec("original", "lateral").train_attack == "none"
    assert r.spec("ssat", "lateral").train_attack == "lateral"
    from trajrobust.runkey import run_key

    assert run_key(r.spec("test-smoothing", "ade"), "model") == run_key(r.spec("test-smoothing", "lateral"), "model")


@pytest.mark.slow
def test_interrupted_training_resumes_from_its_last_epoch(tmp_path):
    """SIGKILL a real `bench run` after its first epoch checkpoint, rerun, and get the numbers of
    an uninterrupted run."""
    cache = tmp_path / "cache"
    args = [sys.executable, "-m", "trajrobust.cli", "run", "--preset", "smoke", "--test-attack", "none",
            "--set", "train.epochs=8", "--set", "sizes.train=320", "--cache-dir", str(cache), "--no-track"]
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    proc = subprocess.Popen(args, cwd=tmp_path, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    deadline = time.time() + 240
    ckpts: list[Path] = []
    while time.time() < deadline and proc.poll() is None:
        ckpts = list(cache.glob("models/*/benign/last.pt"))
        if ckpts:
            break
        time.sleep(0.05)
    assert ckpts, "no epoch checkpoint appeared"
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert not list(cache.glob("models/*/model.safetensors")), "training finished before the kill"
    rerun = subprocess.run(args, cwd=tmp_path, env=env, capture_output=True, text=True, timeout=600)
    assert rerun.returncode == 0, rerun.stderr[-2000:]
    assert "resuming after epoch" in rerun.stdout + rerun.stderr
    fresh = subprocess.run(args[:-3] + ["--cache-dir", str(tmp_path / "fresh"), "--no-track"], cwd=tmp_path,
                           env=env, capture_output=True, text=True, timeout=600)

    def ade_line(text: str) -> str:
        return next(line for line in text.splitlines() if line.startswith("all "))

    assert ade_line(rerun.stdout) == ade_line(fresh.stdout)


def test_a_tracked_run_lasts_as_long_as_its_work(tmp_path, capsys):
    from trajrobust import store

    uri = f"sqlite:///{tmp_path}/mlflow.db"
    rc = main(["run", "--preset", "smoke", "--test-attack", "ade", "--cache-dir", str(tmp_path / "c"), "--quiet",
               "--tracking-uri", uri])
    assert rc == 0
    run = store.client(uri).get_run(capsys.readouterr().out.strip().split("(run ")[-1].rstrip(")"))
    assert run.info.status == "FINISHED"
    # created before training and attacks: its duration covers the run's own wall time
    wall = run.data.metrics["v1/run/wall_seconds"]
    assert (run.info.end_time - run.info.start_time) / 1000 >= 0.9 * wall > 0
