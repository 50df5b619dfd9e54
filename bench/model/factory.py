"""A fresh predictor (any registered model), and the training loss of whichever network a defense
trains. The factory knows no defense: a defense makes its network around the predictor
(:meth:`trajrobust.api.Defense.build_network`)."""

from __future__ import annotations

from typing import Any

import torch
from torch import nn

from trajrobust.model.loss import loss_options, trajectory_loss
from trajrobust.presets import ModelConfig
from trajrobust.registry import DEFAULT_PREDICTOR, MODELS


def build_predictor(cfg: ModelConfig, t_hist: int, t_fut: int, model: str = DEFAULT_PREDICTOR) -> nn.Module:
    """A fresh network of the registered predictor ``model``."""
    return MODELS.get(model)(cfg, t_hist, t_fut)


def model_loss(model: nn.Module, pred: Any, fut: torch.Tensor, has_fut: torch.Tensor | None = None,
               weights: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
    """The model's own training loss of ``pred`` (``Model.loss``; LaneGCN's for a model without one)."""
    own = getattr(model, "loss", None)
    if own is not None:
        return own(pred, fut, has_fut, weights=weights)
    return trajectory_loss(pred, fut, has_fut, weights=weights, **loss_options(model.cfg))
