"""Train-time smoothing (Zhang et al. 2022, "On Adversarial Robustness of Trajectory Prediction
for Autonomous Vehicles", smooth=1; the SSAT paper's "Train-time Smo." row).

The model is trained on smoothed target histories and the history is smoothed at test time too:
a 3-point moving average with the endpoints kept (``transforms.smooth3``). The smoothing is
part of the attacked inference path, so the attack optimises through it.
"""

from __future__ import annotations

import torch

from trajrobust.api import Defense, register_defense
from trajrobust.defenses import papers as PAPERS
from trajrobust.defenses.original import train_benign
from trajrobust.defenses.transforms import smooth3
from trajrobust.model.factory import model_loss
from trajrobust.presets import BENIGN_TRAIN_FIELDS
from trajrobust.train import FitContext


@register_defense
class TrainSmoothing(Defense):
    """Trained on smoothed histories, smoothed at test time. ``bench run --defense train-smoothing``."""

    name = "train-smoothing"
    label = "Train-time Smo."
    paper = PAPERS.ZHANG
    paper_order = 1
    train_fields = BENIGN_TRAIN_FIELDS

    def preprocess(self, hist: torch.Tensor) -> torch.Tensor:
        return smooth3(hist)

    def fit(self, ctx: FitContext) -> torch.nn.Module:
        def step(model, batch, epoch):
            return model_loss(model, model(batch, smooth3(batch.hist)), batch.fut, batch.has_fut)

        return train_benign(self, ctx, step=step)
