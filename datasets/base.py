"""The dataset half of the plugin API, free of torch: what a dataset adapter needs.

:mod:`trajrobust.api` re-exports everything here (plugins import from there). The adapters import
this module instead, so that the worker processes that parse a split never load torch (about a
second of start-up each).
"""

from __future__ import annotations

import os
from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar

from trajrobust.datasets.limits import DEFAULT_PERCENTILE, PhysicalLimits
from trajrobust.datasets.scenario import Scenario
from trajrobust.registry import DATASETS, registration_decorator
from trajrobust.cachepaths import DEFAULT_CACHE

__all__ = ["DatasetOptions", "ScenarioSet", "Dataset", "register_dataset", "progress_off"]


def progress_off() -> bool:
    """True under ``--quiet`` (``TQDM_DISABLE=1``): tqdm reads that variable only for arguments a
    call leaves at their default, so bars that pass ``disable=`` themselves must ask."""
    return os.environ.get("TQDM_DISABLE", "").lower() in ("1", "true", "yes")


@dataclass
class DatasetOptions:
    """What a dataset needs to build a split. ``sizes`` caps scenarios per split (None = all)."""

    root: Path | None = None
    seed: int = 0
    sizes: dict[str, int | None] = field(default_factory=dict)
    on_error: str = "raise"  # "raise" | "skip"
    # the computed limits' per-frame percentile (None = the maximum, Zhang's get_physical_constraints)
    limits_percentile: float | None = DEFAULT_PERCENTILE
    # use the adapter's published reference limits where it declares them (Dataset.reference_limits)
    reference_limits: bool = True
    cache_dir: Path = Path(DEFAULT_CACHE)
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
    #: published limits with their source (e.g. Zhang et al.'s constants for ApolloScape); None =
    #: computed from the training split by the percentile rule (trajrobust.datasets.limits)
    reference_limits: ClassVar[PhysicalLimits | None] = None

    def declared_limits(self, opts: DatasetOptions) -> PhysicalLimits | None:
        """The reference limits when the dataset declares them and ``opts`` asks for them."""
        return self.reference_limits if opts.reference_limits else None

    @abstractmethod
    def fingerprint(self, split: str, opts: DatasetOptions) -> dict[str, Any]:
        """JSON-able description of the raw input of ``split`` (file names, sizes, mtimes, or the
        generator's parameters). Any change must change it: it keys the cache."""

    @abstractmethod
    def build(self, split: str, opts: DatasetOptions) -> ScenarioSet:
        """Parse or generate ``split`` (uncached; :func:`trajrobust.datasets.load_split` caches)."""


register_dataset = registration_decorator(DATASETS, Dataset)
