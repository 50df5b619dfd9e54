"""``bench run`` explains itself (issue 41): a plan before any work, counts that say what they are,
plain progress lines and no bar in a log, and an end that names where the results went."""

from __future__ import annotations

import os
import re
import subprocess
import sys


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
    assert re.search(r"\[benign\] epoch 2/2: .*val_ade=", text)  # a plain line per epoch, no bar
    # every count says what it is, with the reason the code has for it
    default = next(line for line in lines if line.startswith("default setting: "))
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
