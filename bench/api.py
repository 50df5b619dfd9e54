"""The plugin API: everything a third-party dataset, attack or defense needs, from one module.

Stable across releases (additions only). A plugin package declares an entry point in one of the
groups ``trajrobust.datasets``, ``trajrobust.attacks``, ``trajrobust.defenses`` that loads either a
subclass of :class:`Dataset`, :class:`Attack` or :class:`Defense` (registered under its ``name``)
or a module that registers its classes with :func:`register_dataset`, :func:`register_attack`,
:func:`register_defense` on import. See README "Writing a plugin" and ``tests/plugins/``.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, ClassVar, Protocol, TypeVar

import torch

from trajrobust.batch import Batch, collate
from trajrobust.datasets.limits import PhysicalLimits
from trajrobust.datasets.scenario import LaneGraph, Scenario
from trajrobust.metrics import Truth
from trajrobust.registry import ATTACKS, DATASETS, DEFENSES

__all__ = [
    "Batch", "collate", "Scenario", "LaneGraph", "PhysicalLimits", "Truth",
    "DatasetOptions", "ScenarioSet", "Dataset", "Prediction", "Predictor", "Attack", "Defense",
    "register_dataset", "register_attack", "register_defense",
]

C = TypeVar("C", bound=type)


# ---------------------------------------------------------------------------------------------
# Datasets

@dataclass
class DatasetOptions:
    """What a dataset needs to build a split. ``sizes`` caps scenarios per split (None = all)."""

    root: Path | None = None
    seed: int = 0
    sizes: dict[str, int | None] = field(default_factory=dict)
    on_error: str = "raise"  # "raise" | "skip"
    limits_percentile: float | None = None  # None = maxima (Zhang); e.g. 99.9
    cache_dir: Path = Path(".trajrobust_cache")
    extra: dict[str, Any] = field(default_factory=dict)


@dataclass
class ScenarioSet:
    """One split of a dataset, ready for batching."""

    dataset: str
    split: str
    scenarios: list[Scenario]
    limits: PhysicalLimits
    dt_s: float
    t_hist: int
    t_fut: int
    has_map: bool
    cache_key: str = ""
    # counts of valid-but-unusable or skipped scenarios by reason, and skipped malformed files
    report: dict[str, Any] = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.scenarios)


class Dataset(ABC):
    """A source of scenarios. Subclasses set the class attributes and implement two methods."""

    name: ClassVar[str]
    version: ClassVar[str] = "1"  # bump when parsing changes: it is part of the cache key
    dt_s: ClassVar[float]
    t_hist: ClassVar[int]
    t_fut: ClassVar[int]
    splits: ClassVar[tuple[str, ...]] = ("train", "val", "test")

    @abstractmethod
    def fingerprint(self, split: str, opts: DatasetOptions) -> dict[str, Any]:
        """JSON-able description of the raw input of ``split`` (file names, sizes, mtimes, or the
        generator's parameters). Any change must change it: it keys the cache."""

    @abstractmethod
    def build(self, split: str, opts: DatasetOptions) -> ScenarioSet:
        """Parse or generate ``split`` (uncached; :func:`trajrobust.datasets.load_split` caches)."""


# ---------------------------------------------------------------------------------------------
# Predictions and attacks

@dataclass
class Prediction:
    traj: torch.Tensor  # (B, K, Tf, 2) anchor-relative world frame, modes sorted by nothing
    scores: torch.Tensor  # (B, K) higher = more likely
    extras: dict[str, torch.Tensor] = field(default_factory=dict)  # e.g. SSAT latents

    def top(self) -> torch.Tensor:
        """(B, Tf, 2): the top-scoring mode, the one every metric and attack uses."""
        idx = self.scores.argmax(dim=1)
        return self.traj[torch.arange(self.traj.shape[0], device=self.traj.device), idx]


class Predictor(Protocol):
    """A defense's whole inference path: ``predictor(batch, hist)`` with ``hist`` (B, Th, 2)
    replacing ``batch.hist`` (anchor-relative world frame). Must be differentiable in ``hist``."""

    def __call__(self, batch: Batch, hist: torch.Tensor) -> Prediction: ...


class Attack(ABC):
    """An attack objective. The optimiser, the bound and the physical limits are shared
    (``trajrobust.attacks.pgd``); a subclass only says what to maximise and how success is read.

    ``objective`` and ``metric`` take the top-mode prediction ``pred`` (B, Tf, 2) and the
    benign :class:`Truth` and return one value per scenario (B,).
    """

    name: ClassVar[str]
    step_scale: ClassVar[float] = 1.0  # Zhang divides the step by 10 for ade/fde
    metric_name: ClassVar[str]  # the table metric this attack is judged by: ade|fde|lateral|longitudinal
    metric_sign: ClassVar[float] = 1.0  # -1 for attacks towards left/back: success = metric moved that way

    @abstractmethod
    def objective(self, pred: torch.Tensor, truth: Truth) -> torch.Tensor:
        """Value to maximise, per scenario (differentiable)."""

    @abstractmethod
    def metric(self, pred: torch.Tensor, truth: Truth) -> torch.Tensor:
        """The attacked-direction metric (ADE for ade/fde, signed deviation otherwise), per scenario."""


class Defense(ABC):
    """How a model is built, trained and run at test time.

    ``fit`` receives a :class:`trajrobust.train.FitContext` (data, preset, train attack, the cached
    benign model, checkpointing) and returns the trained model. ``preprocess`` is the test-time
    input transform of the target history (identity by default); it must be differentiable so
    attacks see the whole inference path.
    """

    name: ClassVar[str]
    uses_train_attack: ClassVar[bool] = False
    model_kind: ClassVar[str] = "lanegcn"  # "lanegcn" or "ssat" (LaneGCN features + AAE head)
    requires: ClassVar[tuple[str, ...]] = ()  # defenses whose trained models fit() starts from

    def config(self) -> dict[str, Any]:
        """Options that change the result; part of the run key."""
        return {}

    def preprocess(self, hist: torch.Tensor) -> torch.Tensor:
        return hist

    @abstractmethod
    def fit(self, ctx: Any) -> torch.nn.Module:
        """Train and return the model (use ``ctx`` for data, checkpoints and the benign model)."""


# ---------------------------------------------------------------------------------------------
# Registration decorators

def _decorator(registry, base: type) -> Callable[[C], C]:
    def register(cls: C) -> C:
        if not (isinstance(cls, type) and issubclass(cls, base)):
            raise TypeError(f"{cls!r} must subclass trajrobust.api.{base.__name__}")
        if not getattr(cls, "name", None):
            raise TypeError(f"{cls.__name__} needs a class attribute `name`")
        registry.add(cls.name, cls)
        return cls
    return register


register_dataset = _decorator(DATASETS, Dataset)
register_attack = _decorator(ATTACKS, Attack)
register_defense = _decorator(DEFENSES, Defense)
