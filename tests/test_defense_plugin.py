"""A third-party defense installed from its own package shows in `bench list` with its
distribution and version and runs through `bench run`."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest


@pytest.mark.slow
def test_example_defense_plugin_lists_and_runs(tmp_path):
    src = Path(__file__).resolve().parent / "plugins" / "example_defense"
    work = tmp_path / "src"
    shutil.copytree(src, work)
    site = tmp_path / "site"
    pip = subprocess.run([sys.executable, "-m", "pip", "install", "--no-deps", "--no-build-isolation", "--quiet",
                          "--target", str(site), str(work)], capture_output=True, text=True, timeout=300)
    assert pip.returncode == 0, pip.stderr[-2000:]
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(site), os.environ.get("PYTHONPATH", "")])}

    def bench(*args: str) -> str:
        out = subprocess.run([sys.executable, "-m", "trajrobust.cli", *args], capture_output=True, text=True,
                             env=env, cwd=tmp_path, timeout=600)
        assert out.returncode == 0, out.stderr[-3000:]
        return out.stdout

    listing = bench("list", "defenses")
    line = next(ln for ln in listing.splitlines() if ln.startswith("gauss-smoothing"))
    assert "trajrobust-example-defense 0.2.0" in line
    out = bench("run", "--defense", "gauss-smoothing", "--preset", "smoke", "--test-attack", "lateral",
                "--cache-dir", str(tmp_path / "cache"), "--no-track", "--quiet")
    assert "defense=gauss-smoothing" in out and "lateral" in out
