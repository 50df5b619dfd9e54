"""What a run will train or reuse, known before it starts: every model it uses, those its defense
starts from first (``Defense.requires``), each with its model key and what the cache holds of it."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

from trajrobust import cachepaths
from trajrobust.registry import DEFENSES
from trajrobust.runkey import run_key

CACHED, RESUMES, TRAINS = "cached", "resumes", "trains"


@dataclass(frozen=True)
class Stage:
    """One model of the run: the defense that trains it, under which train attack, its model key,
    its weights file and ``state``: cached (loaded), resumes (an interrupted training's checkpoints
    are there) or trains (from scratch)."""

    defense: str
    label: str
    train_attack: str
    model_key: str
    weights: Path
    state: str


def stages(runner: Any, defense: str, train_attack: str) -> list[Stage]:
    """The models ``runner`` uses to run ``defense``, dependencies first, each once. A cached
    model's dependencies are not used (``Runner.model`` loads its weights and trains nothing), so
    they are not listed: the plan never says "to train" of a model the run does not touch."""
    out: list[Stage] = []

    def visit(name: str, options: dict[str, Any] | None, attack: str) -> None:
        spec = runner.spec(name, attack, options)
        key = run_key(spec, "model")
        state = state_of(runner.cache_dir, key)
        if state != CACHED:
            wanted = runner.defense(name, options).required_options()
            for dep in DEFENSES.get(name).requires:  # a dependency is trained under no attack (Runner._copy)
                visit(dep, wanted.get(dep, {}), "none")
        if all(s.model_key != key for s in out):
            out.append(Stage(name, DEFENSES.get(name).label or name, spec.train_attack, key,
                             cachepaths.model_weights(runner.cache_dir, key), state))

    visit(defense, None, train_attack)
    return out


def state_of(cache_dir: Path, model_key: str) -> str:
    """What the cache holds of a model: its final weights, or the checkpoints of a training that
    stopped (each stage's ``last.pt`` or finished ``final.safetensors``), or nothing."""
    if cachepaths.model_weights(cache_dir, model_key).is_file():
        return CACHED
    work = cachepaths.model_dir(cache_dir, model_key)
    if any(work.glob("*/last.pt")) or any(work.glob("*/final.safetensors")):
        return RESUMES
    return TRAINS
