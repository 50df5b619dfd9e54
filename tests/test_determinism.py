"""Training is the same in every process: two ``bench run`` processes train the same model key at
the same time while a third process keeps a core busy, and their weights must be bit-identical.

Two torch threads, as the quick preset had: before the model's gathers became ``index_select`` (whose
backward adds in index order) this set-up trained different weights in every process (validation ADE
3.15 to 4.32 m across four processes, docs/DETERMINISM.md "Determinism"). A smoke-sized model did not show it, so
the model here is quick's, on fewer scenarios and epochs.
"""

from __future__ import annotations

import hashlib
import os
import subprocess
import sys
from pathlib import Path

import pytest

REPRO = ["--preset", "quick", "--set", "sizes.train=300", "--set", "sizes.val=40", "--set", "sizes.test=40",
         "--set", "train.epochs=3", "--set", "train.lr_steps=[2]",
         "--set", "beat_constant_velocity=false",  # 3 epochs on 300 scenarios: bits compared, not quality
         "--test-attack", "none", "--no-track", "--quiet", "--threads", "2"]


def _weights_hashes(cache: Path) -> list[str]:
    files = sorted((cache / "models").rglob("model.safetensors"))
    return [hashlib.sha256(f.read_bytes()).hexdigest() for f in files]


@pytest.mark.slow
def test_two_processes_under_load_train_identical_weights(tmp_path: Path) -> None:
    env = {k: v for k, v in os.environ.items() if k not in ("MKL_DYNAMIC", "OMP_NUM_THREADS", "MKL_NUM_THREADS")}
    busy = subprocess.Popen([sys.executable, "-c", "while True: pass"])
    try:
        procs = [subprocess.Popen([sys.executable, "-m", "trajrobust.cli", "run", *REPRO, "--cache-dir",
                                   str(tmp_path / name)], env=env, stdout=subprocess.PIPE,
                                  stderr=subprocess.STDOUT, text=True) for name in ("a", "b")]
        outs = [p.communicate(timeout=600)[0] for p in procs]
    finally:
        busy.kill()
    for p, out in zip(procs, outs):
        assert p.returncode == 0, out[-2000:]
    a, b = _weights_hashes(tmp_path / "a"), _weights_hashes(tmp_path / "b")
    assert len(a) == 1 and a == b, "the same model key trained different weights in two processes"
