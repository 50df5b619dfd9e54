"""Original Model: the LaneGCN-style predictor trained on benign data (the paper's baseline).

Every other defense starts from, or is compared against, this model. Training: Adam with the
preset's step schedule on LaneGCN's loss (smooth L1 on the best mode, Eq. 2 of the paper, plus
the max-margin mode-score loss).
"""

from __future__ import annotations

from typing import Any

import torch

from trajrobust.api import Defense, register_defense
from trajrobust.defenses import papers as PAPERS
from trajrobust.model.factory import model_loss
from trajrobust.predictor import DefendedPredictor
from trajrobust.presets import BENIGN_TRAIN_FIELDS
from trajrobust.train import FitContext, fit_stage, val_metrics_fn


def benign_step(model: torch.nn.Module, batch: Any, epoch: int) -> dict[str, torch.Tensor]:
    return model_loss(model, model(batch), batch.fut, batch.has_fut)


def train_benign(defense: Defense, ctx: FitContext, stage: str = "benign", step=benign_step) -> torch.nn.Module:
    """Benign training with the preset's schedule (shared by the defenses that train from scratch)."""
    tc = ctx.preset.train
    model = ctx.build_model()
    return fit_stage(ctx, model, stage, step, epochs=tc.epochs, lr=tc.lr, lr_steps=tc.lr_steps,
                     eval_fn=val_metrics_fn(ctx, lambda m: DefendedPredictor(m, defense)))


@register_defense
class Original(Defense):
    """The predictor trained on benign data. Usage: ``bench run --defense original``."""

    name = "original"
    label = "Original"
    paper = PAPERS.LANEGCN
    paper_order = 0
    train_fields = BENIGN_TRAIN_FIELDS

    def fit(self, ctx: FitContext) -> torch.nn.Module:
        return train_benign(self, ctx)
