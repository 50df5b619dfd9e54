"""What a run records about where it ran: git commit, package versions, device, plugin sources, defense facts."""

from __future__ import annotations

import functools
import json
import os
import platform
import socket
import subprocess
from pathlib import Path

import numpy as np

from trajrobust import kernels
from trajrobust.registry import ATTACKS, DATASETS, DEFENSES
from trajrobust.store import schema as S

# ---------------------------------------------------------------------------------------------
# Provenance

@functools.lru_cache(maxsize=1)
def git_info() -> dict[str, str]:
    """Commit and dirty flag of the checkout the package runs from (empty when it is no checkout)."""
    root = Path(__file__).resolve().parents[2]  # bench/store/provenance.py -> the checkout
    if not (root / ".git").exists():
        return {}
    try:
        commit = subprocess.run(["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True, text=True,
                                timeout=10, check=True).stdout.strip()
        dirty = subprocess.run(["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, timeout=20).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return {}
    return {"git_commit": commit, "git_dirty": "true" if dirty else "false"}


@functools.lru_cache(maxsize=1)
def versions() -> dict[str, str]:
    from importlib import metadata

    import torch

    def v(dist: str) -> str:
        try:
            return metadata.version(dist)
        except metadata.PackageNotFoundError:
            return "unknown"

    return {"version": v("trajrobust"), "torch_version": torch.__version__, "mlflow_version": v("mlflow"),
            "numpy_version": np.__version__, "python_version": platform.python_version()}


def environment_tags(device: str) -> dict[str, str]:
    tags = {S.tag(k): val for k, val in {**git_info(), **versions()}.items()}
    # MLflow's own source tags, so its UI shows the command and commit of every run
    tags.update({"mlflow.source.name": "bench", "mlflow.source.type": "LOCAL"})
    if git_info().get("git_commit"):
        tags["mlflow.source.git.commit"] = git_info()["git_commit"]
    # the CPU kernels' instruction set (pinned "avx2", or e.g. "native-AVX512"): part of a CPU run's key
    tags[S.tag("kernels")] = kernels.describe()
    tags.update({S.tag("device"): str(device), S.tag("host"): socket.gethostname(), S.tag("pid"): str(os.getpid()),
                 S.tag("metric_schema"): S.SCHEMA})
    return tags


def defense_facts_tag(defense: str) -> str:
    """The defense's :meth:`~trajrobust.api.Defense.facts` as the JSON of the run's tag (reports read it)."""

    return json.dumps(DEFENSES.get(defense).facts(), sort_keys=True)


def plugin_tags(dataset: str, defenses: list[str], attacks: list[str]) -> dict[str, str]:
    """``trajrobust.plugin.<kind>.<name>`` = the registry's source of each entry a run used."""

    out = {S.tag(f"plugin.dataset.{dataset}"): DATASETS.source(dataset)}
    for d in defenses:
        out[S.tag(f"plugin.defense.{d}")] = DEFENSES.source(d)
    for a in attacks:
        if a != "none":
            out[S.tag(f"plugin.attack.{a}")] = ATTACKS.source(a)
    return out
