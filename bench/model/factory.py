"""Model kinds a defense can ask for: ``lanegcn`` (the run's predictor, any registered model; the
name is historical) or ``ssat`` (the predictor's declared features + the semi-supervised adversarial
autoencoder head), and the training loss of whichever model a defense trains."""

from __future__ import annotations

from typing import Any

import torch
from torch import nn

from trajrobust.presets import ModelConfig

DEFAULT_MODEL = "lanegcn"


def build_model(kind: str, cfg: ModelConfig, t_hist: int, t_fut: int, model: str = DEFAULT_MODEL) -> nn.Module:
    """A fresh network of ``kind`` on the registered predictor ``model``."""
    from trajrobust.registry import MODELS

    cls = MODELS.get(model)
    if kind == "lanegcn":
        return cls(cfg, t_hist, t_fut)
    if kind == "ssat":
        from trajrobust.model.ssat import SSATModel

        extractor = cls(cfg, t_hist, t_fut)
        if getattr(extractor, "feature_dim", None) is None:
            raise ValueError(f"model {model!r} ({MODELS.source(model)}) declares no feature tensor (feature_dim is "
                             f"None): SSAT and its variants put their autoencoder head on it; use a defense that is "
                             f"predictor-agnostic (original, smoothing, augmentation, standard-at)")
        return SSATModel(cfg, t_hist, t_fut, extractor=extractor)
    raise ValueError(f"unknown model kind {kind!r}; valid: lanegcn, ssat")


def model_loss(model: nn.Module, pred: Any, fut: torch.Tensor, has_fut: torch.Tensor | None = None,
               weights: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
    """The model's own training loss of ``pred`` (``Model.loss``; LaneGCN's for a model without one)."""
    own = getattr(model, "loss", None)
    if own is not None:
        return own(pred, fut, has_fut, weights=weights)
    from trajrobust.model.lanegcn import loss_options, trajectory_loss

    return trajectory_loss(pred, fut, has_fut, weights=weights, **loss_options(model.cfg))
