"""Test-time smoothing (Zhang et al. 2022, smooth=2; the SSAT paper's "Test-time Smo." row).

The benign `original` model, with the target history smoothed by a 3-point moving average
(endpoints kept) before prediction. Differentiable, so attacks are adaptive through it.
"""

from __future__ import annotations

import torch

from trajrobust.api import Defense, register_defense
from trajrobust.defenses import papers as PAPERS
from trajrobust.defenses.transforms import smooth3
from trajrobust.presets import BENIGN_TRAIN_FIELDS
from trajrobust.train import FitContext


@register_defense
class TestSmoothing(Defense):
    """The original model with test-time smoothing. ``bench run --defense test-smoothing``."""

    name = "test-smoothing"
    label = "Test-time Smo."
    paper = PAPERS.ZHANG
    paper_order = 2
    requires = ("original",)  # defenses whose trained models this one starts from
    train_fields = BENIGN_TRAIN_FIELDS  # Original's model as it is
    __test__ = False  # not a pytest test class despite the name

    def preprocess(self, hist: torch.Tensor) -> torch.Tensor:
        return smooth3(hist)

    def fit(self, ctx: FitContext) -> torch.nn.Module:
        return ctx.benign_model()
