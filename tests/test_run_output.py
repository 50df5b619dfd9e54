"""``bench run`` explains itself (issue 41): a plan before any work, counts that say what they are,
plain progress lines and no bar in a log, and an end that names where the results went."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import time

import pytest


def test_a_redirected_run_reads_cleanly_plan_first_and_names_its_run(tmp_path):
    uri = f"sqlite:///{tmp_path}/mlflow.db"
    log = tmp_path / "run.log"
    args = [sys.executable, "-m", "trajrobust.cli", "run", "--preset", "smoke", "--defense", "original",
            "--test-attack", "ade", "--cache-dir", str(tmp_path / "cache"), "--tracking-uri", uri]
    with log.open("wb") as fh:  # stdout and stderr into one file, as `> run.log 2>&1` does
        rc = subprocess.run(args, cwd=tmp_path, stdout=fh, stderr=subprocess.STDOUT,
                            env={**os.environ, "TRAJROBUST_TRACEBACK": "1"}).returncode
    text = log.read_text()
    assert rc == 0, text[-2000:]
    assert "\x1b" not in text and "\r" not in text, "escape codes or carriage returns in a log"
    lines = text.splitlines()
    plan = lines.index(next(line for line in lines if line.startswith("Plan: original on synthetic")))
    key = re.search(r"model ([0-9a-f]{16}), to train", lines[plan + 1]).group(1)
    training = lines.index(f"[benign] training model {key}: epochs 1-2")
    threat = next(i for i, line in enumerate(lines) if line.startswith("Threat model: ade on the target's"))
    assert plan < threat < training
    # smoke's models do not beat constant velocity (its guard is off): the plan says so, not the user's guess
    note = next(i for i, line in enumerate(lines) if line.startswith("Note: preset smoke checks the plumbing only"))
    assert plan < note < threat and "Its numbers are not results" in lines[note]
    # the plan says per setting how many scenarios it attacks, before the work: the n of the table
    planned = re.search(r"default \(.*: (\d+) left out, (\d+) attacked\)", lines[threat])
    assert planned, lines[threat]
    assert re.search(r"on a seeded draw of up to \d+ of the test split's 24 scenarios", lines[threat])
    row = next(line for line in lines if re.match(r"ade +\d+ ", line))
    assert int(row.split()[1]) == int(planned.group(2))
    paper = re.search(r"paper \(.*: (\d+) attacked, \d+ of them over the limits\)", lines[threat])
    assert paper and int(next(line for line in lines if line.startswith("paper.ade ")).split()[1]) == int(paper.group(1))
    assert re.search(r"\[benign\] epoch 2/2: .*val_ade=", text)  # a plain line per epoch, no bar
    # every count says what it is, with the reason the code has for it
    default = next(line for line in lines if line.startswith("default setting: "))
    assert default.startswith(f"default setting: {planned.group(1)} of the test split's 24")
    assert re.match(r"default setting: \d+ of the test split's 24 scenarios have a benign trace .* already over "
                    r"the limits .*over_limits='exclude': left out of the draw: under fixed limits no perturbation "
                    r"of them is feasible", default)
    assert "over / unattacked" not in text
    # the end names the model, the MLflow store and the run, which is there and finished
    assert f"model {key} (trained now): " in text
    run_id = re.fullmatch(rf"tracked in {re.escape(uri)}, experiment trajrobust-synthetic \(run ([0-9a-f]+)\)",
                          lines[-1]).group(1)
    from trajrobust import store

    assert store.client(uri).get_run(run_id).info.status == "FINISHED"


def test_ctrl_c_says_what_was_kept_and_how_to_resume_without_a_traceback(tmp_path, monkeypatch, capsys):
    from trajrobust import cli
    from trajrobust.cli import run as run_cli

    def interrupted(args):
        raise KeyboardInterrupt

    monkeypatch.delenv("TRAJROBUST_TRACEBACK", raising=False)
    monkeypatch.setattr(run_cli, "cmd_run", interrupted)
    rc = cli.main(["run", "--preset", "smoke", "--cache-dir", str(tmp_path / "cache"), "--tracking-uri",
                   f"sqlite:///{tmp_path}/mlflow.db"])
    err = capsys.readouterr().err
    assert rc == 130 and "Traceback" not in err
    assert "bench: interrupted." in err and f"{tmp_path / 'cache'}/models" in err
    assert "run the same command again to resume" in err and "marked FAILED" in err
    rc = cli.main(["run", "--preset", "smoke", "--cache-dir", str(tmp_path / "cache"), "--no-track"])
    assert rc == 130 and "MLflow" not in capsys.readouterr().err  # nothing was tracked


@pytest.mark.slow
def test_a_run_stopped_by_sigint_resumes_from_its_last_epoch(tmp_path):
    """A real SIGINT in the middle of a training: one line, no traceback; the rerun's plan and
    training say they resume."""
    env = {k: v for k, v in os.environ.items() if k != "TRAJROBUST_TRACEBACK"}
    args = [sys.executable, "-m", "trajrobust.cli", "run", "--preset", "smoke", "--defense", "original",
            "--test-attack", "none", "--cache-dir", str(tmp_path / "cache"), "--no-track", "--set", "train.epochs=200"]
    log = tmp_path / "run.log"
    with log.open("wb") as fh:
        proc = subprocess.Popen(args, cwd=tmp_path, stdout=fh, stderr=subprocess.STDOUT, env=env)
        deadline = time.time() + 300
        while "epoch 3/200" not in log.read_text() and time.time() < deadline and proc.poll() is None:
            time.sleep(0.1)
        proc.send_signal(signal.SIGINT)
        rc = proc.wait(timeout=120)
    text = log.read_text()
    assert rc == 130, text[-2000:]
    assert "Traceback" not in text and "bench: interrupted." in text and "to resume" in text
    rerun = subprocess.Popen(args, cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, env=env, text=True)
    first = [rerun.stdout.readline() for _ in range(8)]
    rerun.send_signal(signal.SIGINT)
    rerun.communicate(timeout=120)
    assert any("to train, resuming from its checkpoints" in line for line in first), first
    assert any(re.match(r"\[benign\] resuming after epoch \d+ of 200", line) for line in first), first


def test_an_export_folder_that_cannot_be_written_fails_before_any_work(tmp_path, capsys):
    from trajrobust import cli

    blocker = tmp_path / "a-file"
    blocker.write_text("")
    for target, why in ((blocker, "is a file, not a folder"), (blocker / "sub", "not a writable folder")):
        rc = cli.main(["run", "--preset", "smoke", "--test-attack", "ade", "--cache-dir", str(tmp_path / "cache"),
                       "--no-track", "--export", str(target)])
        out, err = capsys.readouterr()
        assert rc == 2 and f"--export {target}: {why}" in err, err
        assert "Plan:" not in out and not (tmp_path / "cache" / "models").exists()  # nothing trained


def test_a_device_torch_does_not_know_is_refused_naming_the_option(tmp_path, capsys):
    from trajrobust import cli

    with pytest.raises(SystemExit) as stop:
        cli.main(["run", "--preset", "smoke", "--no-track", "--cache-dir", str(tmp_path), "--device", "nonsense"])
    err = capsys.readouterr().err
    assert stop.value.code == 2 and "argument --device: 'nonsense' is not a device: cpu, cuda or cuda:N" in err, err
    from trajrobust.cli.args import device_name

    assert [device_name(d) for d in ("cpu", "cuda", "cuda:1")] == ["cpu", "cuda", "cuda:1"]  # kept as given


def test_a_test_attack_list_with_an_empty_item_or_none_beside_names_is_refused(tmp_path, capsys):
    from trajrobust import cli
    from trajrobust.runner import parse_test_attacks

    for bad, why in (("ade,,lateral", "an empty item"), (",", "an empty item"), ("", "an empty item"),
                     ("none,ade", "'none' (benign only) beside attack names")):
        rc = cli.main(["run", "--preset", "smoke", "--no-track", "--cache-dir", str(tmp_path), "--test-attack", bad])
        out, err = capsys.readouterr()
        assert rc == 2 and f"--test-attack {bad!r}: {why}" in err and "Plan:" not in out, err
    assert parse_test_attacks("ade, lateral") == ["ade", "lateral"] and parse_test_attacks("none") == []
    assert parse_test_attacks("all,fde") == ["ade", "lateral", "longitudinal", "fde"]
    with pytest.raises(ValueError, match=r"--test-attacks 'ade,'"):
        parse_test_attacks("ade,", "--test-attacks")


def test_the_plan_lists_no_dependency_of_a_cached_model(tmp_path):
    """A cached model is loaded and nothing it starts from is touched: the plan must not say that
    a missing dependency is "to train"."""
    from trajrobust import cachepaths
    from trajrobust.runner import RunConfig, Runner
    from trajrobust.runplan import CACHED, TRAINS, stages

    runner = Runner(RunConfig(preset="smoke", defense="ssat", cache_dir=tmp_path, progress=False))
    fresh = stages(runner, "ssat", "ade")
    assert [(s.defense, s.state) for s in fresh] == [("original", TRAINS), ("ssat-benign", TRAINS), ("ssat", TRAINS)]
    weights = cachepaths.model_weights(tmp_path, fresh[2].model_key)  # ssat cached, what it starts from not
    weights.parent.mkdir(parents=True)
    weights.write_bytes(b"")
    assert [(s.defense, s.state) for s in stages(runner, "ssat", "ade")] == [("ssat", CACHED)]


def test_the_attacked_table_says_what_its_shares_are_and_prints_them_alike():
    """success, theta<1 and the deviation keep their decimals (tabulate printed 0.00 as 0 and 1.00 as
    1 beside 0.33), and the header says what each share counts."""
    from types import SimpleNamespace

    from trajrobust.cli.run_result import format_result
    from trajrobust.runner import RunConfig

    attack = {"scenarios": 9, "success_rate": 0.0, "limited_share": 1.0, "effective_deviation_m": 0.01,
              "seconds_per_scenario": 0.02, **{f"{m}_{k}": 1.0 for m in ("ade", "fde", "lateral", "longitudinal")
                                                for k in ("benign", "adv")}}
    result = SimpleNamespace(config=RunConfig(preset="smoke", success_tau_m=0.75), train_attack="none",
                             model_key="0" * 16, num_parameters=1, benign={}, attacks={"ade": attack}, spec=None,
                             training=[], wall_seconds=1.0, train_seconds=0.0)
    text = format_result(result)
    row = next(line for line in text.splitlines() if line.startswith("ade "))
    assert re.search(r" 0\.00 +1\.00 +0\.010 +0\.020$", row), row
    assert "success = share of them moved by more than 0.75 m; theta<1 = share whose perturbation was scaled " \
           "down" in text and "mean |theta*delta| = the applied perturbation's mean length per frame, m" in text


def test_the_end_of_a_cached_run_claims_no_weights_trained_now(tmp_path):
    from types import SimpleNamespace

    from trajrobust.cli.run import where_written

    runner = SimpleNamespace(cache_dir=tmp_path)
    args = SimpleNamespace(tracking_uri="sqlite:///x.db")
    cached = SimpleNamespace(trained_weights={}, model_key="a" * 16, config=SimpleNamespace(dataset="synthetic"))
    text = where_written(runner, cached, args, "r1", [])
    assert "(loaded from the cache)" in text and "trained now" not in text and "Written" not in text
    trained = SimpleNamespace(trained_weights={"a" * 16: tmp_path}, model_key="a" * 16, config=cached.config)
    assert "records.parquet with one row per scenario and attack, the weights trained now)" in where_written(
        runner, trained, args, "r1", [])
