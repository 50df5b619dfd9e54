"""The network SSAT's family trains: the predictor as feature extractor under the semi-supervised
adversarial autoencoder head (docs/METHOD.md §4)."""

from __future__ import annotations

from typing import Any

from torch import nn

from trajrobust.model.ssat import SSATModel
from trajrobust.registry import MODELS


def ssat_network(predictor: nn.Module, cfg: Any, t_hist: int, t_fut: int) -> SSATModel:
    """``predictor`` wrapped in SSAT's head; it must declare the feature tensor the head reads."""
    if getattr(predictor, "feature_dim", None) is None:
        name = next((n for n in MODELS.names() if MODELS.get(n) is type(predictor)), type(predictor).__name__)
        source = MODELS.source(name) if name in MODELS else "not registered"
        raise ValueError(f"model {name!r} ({source}) declares no feature tensor (feature_dim is None): SSAT and "
                         f"its variants put their autoencoder head on it; use a defense that is predictor-agnostic "
                         f"(original, smoothing, augmentation, standard-at)")
    return SSATModel(cfg, t_hist, t_fut, extractor=predictor)


class SSATNetwork:
    """Mixin of the defenses that train SSAT's network (SSAT, its benign stage, Mixup- and Unsup-SSAT)."""

    model_kind = "ssat"

    def build_network(self, predictor: nn.Module, cfg: Any, t_hist: int, t_fut: int) -> SSATModel:
        return ssat_network(predictor, cfg, t_hist, t_fut)
