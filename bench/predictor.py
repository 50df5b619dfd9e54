"""A defense's whole inference path as one callable: test-time preprocessing, then the model."""

from __future__ import annotations

import torch

from trajrobust.api import Defense, Prediction
from trajrobust.batch import Batch


class DefendedPredictor:
    """``predictor(batch, hist)``: the model on ``defense.preprocess(hist)`` (differentiable).

    Attacks call this, so an adaptive attacker sees test-time smoothing like any other layer.
    """

    def __init__(self, model: torch.nn.Module, defense: Defense):
        self.model = model
        self.defense = defense

    def __call__(self, batch: Batch, hist: torch.Tensor | None = None) -> Prediction:
        hist = batch.hist if hist is None else hist
        return self.model(batch, self.defense.preprocess(hist))

    def eval(self) -> "DefendedPredictor":
        self.model.eval()
        return self

    def train(self, mode: bool = True) -> "DefendedPredictor":
        self.model.train(mode)
        return self

    @property
    def training(self) -> bool:
        return self.model.training
