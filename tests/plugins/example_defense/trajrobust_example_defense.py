"""Example defense plugin: the benign model with a 5-tap Gaussian smoothing of the target history
at test time (endpoints kept), differentiable so attacks see through it.

A defense says how its model is trained (``fit``) and how it predicts (``preprocess``); here
training is the cached benign model, as for the built-in ``test-smoothing``.
"""

from __future__ import annotations

from typing import Any

import torch

from trajrobust.api import Defense, register_defense


@register_defense
class GaussSmoothing(Defense):
    """Test-time Gaussian smoothing of the history (example plugin)."""

    name = "gauss-smoothing"
    requires = ("original",)
    # what the tables and cards show (logged with each run: a report needs no plugin installed)
    label = "Gaussian Smo. (example)"
    paper = {"title": "An example defense plugin for trajrobust", "url": "https://example.org/gauss-smoothing"}

    def __init__(self, sigma_frames: float = 1.0):
        self.sigma = float(sigma_frames)

    def config(self) -> dict[str, Any]:
        return {"sigma_frames": self.sigma}

    def preprocess(self, hist: torch.Tensor) -> torch.Tensor:
        k = torch.exp(-0.5 * (torch.arange(-2, 3, dtype=hist.dtype, device=hist.device) / self.sigma) ** 2)
        k = k / k.sum()
        padded = torch.cat([hist[:, :1].expand(-1, 2, -1), hist, hist[:, -1:].expand(-1, 2, -1)], dim=1)
        out = sum(k[i] * padded[:, i:i + hist.shape[1]] for i in range(5))
        return torch.cat([hist[:, :1], out[:, 1:-1], hist[:, -1:]], dim=1)

    def fit(self, ctx) -> torch.nn.Module:
        return ctx.benign_model()
