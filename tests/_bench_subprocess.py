"""``bench`` run as a user runs it: a subprocess with its own store and cache (tests of whole commands)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path
from typing import Callable


def bench_in(env: dict[str, str], cwd: Path) -> Callable[..., subprocess.CompletedProcess]:
    """``bench(*args, ok=True)``: ``python -m trajrobust.cli ARGS`` in ``cwd`` under ``env``; with
    ``ok``, a non-zero exit fails the test, showing the end of its output."""

    def bench(*args: str, ok: bool = True) -> subprocess.CompletedProcess:
        out = subprocess.run([sys.executable, "-m", "trajrobust.cli", *args], capture_output=True, text=True,
                             env=env, cwd=cwd, timeout=900)
        if ok:
            assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-3000:]
        return out

    return bench


def smoke_args(tmp: Path, defense: str = "original") -> tuple[str, list[str]]:
    """(a store under ``tmp``, the options of an in-process ``trajrobust.cli.main`` for a quiet smoke
    command on ``defense`` with its own cache in ``tmp`` and that store)."""
    uri = f"sqlite:///{tmp / 'mlflow.db'}"
    return uri, ["--preset", "smoke", "--defense", defense, "--quiet", "--cache-dir", str(tmp / "cache"),
                 "--tracking-uri", uri]
