"""Model kinds a defense can ask for: ``lanegcn`` (the predictor) or ``ssat`` (LaneGCN features
+ the semi-supervised adversarial autoencoder head)."""

from __future__ import annotations

from torch import nn

from trajrobust.presets import ModelConfig


def build_model(kind: str, cfg: ModelConfig, t_hist: int, t_fut: int) -> nn.Module:
    if kind == "lanegcn":
        from trajrobust.model.lanegcn import LaneGCN

        return LaneGCN(cfg, t_hist, t_fut)
    if kind == "ssat":
        from trajrobust.model.ssat import SSATModel

        return SSATModel(cfg, t_hist, t_fut)
    raise ValueError(f"unknown model kind {kind!r}; valid: lanegcn, ssat")
