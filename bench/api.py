"""The plugin API: everything a third-party dataset, attack or defense needs, from one module.

Stable across releases (additions only). A plugin package declares an entry point in one of the
groups ``trajrobust.datasets``, ``trajrobust.attacks``, ``trajrobust.defenses`` that loads either a
subclass of :class:`Dataset`, :class:`Attack` or :class:`Defense` (registered under its ``name``)
or a module that registers its classes with :func:`register_dataset`, :func:`register_attack`,
:func:`register_defense` on import. See docs/PLUGINS.md "Writing a plugin" and ``tests/plugins/``.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import Any, ClassVar, Protocol

import torch

from trajrobust.batch import Batch, collate
from trajrobust.datasets.base import Dataset, DatasetOptions, ScenarioSet, register_dataset
from trajrobust.datasets.limits import PhysicalLimits
from trajrobust.datasets.scenario import LaneGraph, Scenario
from trajrobust.metrics import Truth
from trajrobust.model.loss import loss_options, trajectory_loss
from trajrobust.model.prediction import Prediction
from trajrobust.registry import ATTACKS, DEFAULT_PREDICTOR, DEFENSES, MODELS, REFERENCE_DEFENSE, registration_decorator  # noqa: F401

__all__ = [
    "Batch", "collate", "Scenario", "LaneGraph", "PhysicalLimits", "Truth",
    "DatasetOptions", "ScenarioSet", "Dataset", "Prediction", "Predictor", "Model", "Attack", "Defense",
    "register_dataset", "register_attack", "register_defense", "register_model",
]

# The dataset classes (DatasetOptions, ScenarioSet, Dataset, register_dataset) live in the torch-free
# trajrobust.datasets.base, Prediction and the default loss in trajrobust.model (below every model),
# and are re-exported here.

# ---------------------------------------------------------------------------------------------
# Predictors and attacks

class Predictor(Protocol):
    """A defense's whole inference path: ``predictor(batch, hist)`` with ``hist`` (B, Th, 2)
    replacing ``batch.hist`` (anchor-relative world frame). Must be differentiable in ``hist``."""

    def __call__(self, batch: Batch, hist: torch.Tensor) -> Prediction: ...


class Model(torch.nn.Module):
    """A trajectory predictor: the network every defense trains and every attack differentiates.

    The contract (checked by :func:`trajrobust.model.contract.check_model`):

    - ``__init__(cfg, t_hist, t_fut)``: ``cfg`` is the preset's :class:`trajrobust.presets.ModelConfig`
      (``width``, ``num_modes`` = K, ...; a model may read only what it needs), ``t_hist``/``t_fut``
      the dataset's observed and predicted frames.
    - ``forward(batch, hist=None)`` -> :class:`Prediction`: ``hist`` (B, Th, 2) replaces
      ``batch.hist`` and must stay differentiable (attacks take its gradient through the whole
      forward pass); ``traj`` (B, K, Tf, 2) and ``scores`` (B, K) in the batch's anchor-relative
      world frame (add ``batch.anchor`` for the dataset's coordinates), K = ``num_modes``. The
      top-scoring mode is what every metric and attack reads; same inputs, same outputs (no random
      numbers in eval mode); outputs on the inputs' device.
    - ``loss(pred, fut, has_fut, weights=None)`` -> ``{"total": scalar, ...}``: the training loss of
      a prediction made in train mode (default: LaneGCN's, best-mode smooth L1 + max-margin scores).
    - Declared: ``uses_map`` (reads the lane graph), ``code_version`` (part of the model key: bump it
      when a change alters results), and ``feature_dim``: the width of :meth:`features`, the per-target
      feature SSAT's autoencoder head sits on, or None when the model has none (SSAT and its variants
      then refuse the model).
    """

    name: ClassVar[str]
    label: ClassVar[str] = ""  # display name in tables and cards (default: ``name``)
    code_version: ClassVar[str] = "1"
    uses_map: ClassVar[bool] = False
    feature_dim: int | None = None

    def features(self, batch: Batch, hist: torch.Tensor | None = None) -> tuple[torch.Tensor, tuple[torch.Tensor, torch.Tensor]]:
        """(B, feature_dim) per-target features and the frame (origin (B, 2), unit heading (B, 2)) that
        ``trajrobust.model.lanegcn.to_world`` maps a local decoder's output back with."""
        raise NotImplementedError(f"model {getattr(self, 'name', type(self).__name__)!r} declares no feature "
                                  f"tensor (feature_dim is None)")

    def loss(self, pred: Prediction, fut: torch.Tensor, has_fut: torch.Tensor | None = None,
             weights: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
        return trajectory_loss(pred, fut, has_fut, weights=weights, **loss_options(getattr(self, "cfg", None)))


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

    def surrogate(self, prediction: Prediction, truth: Truth) -> torch.Tensor:
        """What the optimiser ascends, from the whole prediction (all modes and their scores); the
        best perturbation is still the one with the largest ``objective`` of the top mode. Default:
        ``objective(prediction.top(), truth)``; a score-aware attack overrides it."""
        return self.objective(prediction.top(), truth)


class Defense(ABC):
    """How a model is built, trained and run at test time.

    ``fit`` receives a :class:`trajrobust.train.FitContext` (data, preset, train attack, the cached
    benign model, checkpointing) and returns the trained model. ``preprocess`` is the test-time
    input transform of the target history (identity by default); it must be differentiable so
    attacks see the whole inference path.
    """

    name: ClassVar[str]
    uses_train_attack: ClassVar[bool] = False
    # names the network build_network makes; a fresh network's initial weights are drawn from
    # (seed, model_kind), so two defenses with one kind start from the same weights
    model_kind: ClassVar[str] = DEFAULT_PREDICTOR
    requires: ClassVar[tuple[str, ...]] = ()  # defenses whose trained models fit() starts from
    # the preset's TrainConfig fields fit() reads, its own and those of the models it starts from
    # (None: all of them). Only these enter its model key, so e.g. an adversarial-stage field never
    # retrains Original (trajrobust.presets.BENIGN_TRAIN_FIELDS, AAE_TRAIN_FIELDS)
    train_fields: ClassVar[tuple[str, ...] | None] = None

    def __init_subclass__(cls, **kw: Any) -> None:
        super().__init_subclass__(**kw)
        # not inherited: a subclass of Original that adds a stage reads more than Original does, so
        # unless its own body declares its fields, its key holds them all
        if "train_fields" not in cls.__dict__:
            cls.train_fields = None
    # the inference path draws random numbers (the audit then adds an expectation-over-transformation
    # attack); such a defense must draw them from a generator it seeds, so that results repeat
    randomized: ClassVar[bool] = False

    # What the reports show about the defense, kept here and nowhere else (logged with every run as
    # the tag trajrobust.defense_facts, so tables rebuilt from a store or an export need no plugin):
    label: ClassVar[str] = ""  # display name in tables, figures and cards (default: ``name``)
    paper: ClassVar[dict[str, str] | None] = None  # {"title": ..., "url": ...} of the method's paper
    uses_labels: ClassVar[bool] = False  # training reads the semantic labels (the card says so)
    paper_order: ClassVar[int | None] = None  # its row in the paper's tables (None: after them, by name)
    in_table2: ClassVar[bool] = True  # a row of Table 2 and the planning table
    without_at: ClassVar[str | None] = None  # Tables 3-5: the benign model it is compared with
    in_at_tables: ClassVar[bool] = False  # a row of Tables 3-5 (needs ``without_at``)
    helper: ClassVar[bool] = False  # a model other defenses start from, not a leaderboard entry

    @classmethod
    def facts(cls) -> dict[str, Any]:
        """The facts above as the JSON a run logs (``trajrobust.store.facts`` reads them back)."""
        return {"label": cls.label or cls.name, "paper": dict(cls.paper) if cls.paper else None,
                "uses_labels": bool(cls.uses_labels), "uses_train_attack": bool(cls.uses_train_attack),
                "starts_from": list(cls.requires), "paper_order": cls.paper_order, "in_table2": bool(cls.in_table2),
                "without_at": cls.without_at, "in_at_tables": bool(cls.in_at_tables), "helper": bool(cls.helper)}

    def config(self) -> dict[str, Any]:
        """Options that change the result; part of the run key."""
        return {}

    def required_options(self) -> dict[str, dict[str, Any]]:
        """The options ``fit`` gives each model of ``requires`` it starts from, by defense (absent:
        that defense's defaults); ``bench run`` keys its plan of what it trains or reuses with them."""
        return {}

    def preprocess(self, hist: torch.Tensor) -> torch.Tensor:
        return hist

    def build_network(self, predictor: torch.nn.Module, cfg: Any, t_hist: int, t_fut: int) -> torch.nn.Module:
        """The network this defense trains, made around a fresh ``predictor`` (the run's registered
        model, built from ``cfg``); the predictor itself unless a defense adds to it (SSAT's family
        puts its autoencoder head on the predictor's features)."""
        return predictor

    @abstractmethod
    def fit(self, ctx: Any) -> torch.nn.Module:
        """Train and return the model (use ``ctx`` for data, checkpoints and the benign model)."""


# ---------------------------------------------------------------------------------------------
# Registration decorators

register_attack = registration_decorator(ATTACKS, Attack)
register_defense = registration_decorator(DEFENSES, Defense)
register_model = registration_decorator(MODELS, Model)
