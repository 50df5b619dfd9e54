"""Heuristic augmentation (the SSAT paper's "Heuristic Aug.", after Rebuffi et al. 2021):
training histories get random perturbations within the attacks' bound and physical limits.

The perturbations are smooth random curves (``transforms.smooth_random_curves``; i.i.d. per-frame
noise would be scaled to almost nothing by the jerk limits), scaled by the same feasibility rule
as the attacks. Ours: fine-tunes the benign model for the preset's adversarial epochs, each
sample augmented with probability ``p`` (default 0.5); the mean effective deviation
||theta * delta|| is logged per epoch.
"""

from __future__ import annotations

from typing import Any

import torch

from trajrobust.api import Defense, register_defense
from trajrobust.defenses import papers as PAPERS
from trajrobust.defenses.adversarial import step_seed
from trajrobust.defenses.transforms import augmented_loss, feasible_perturbation, smooth_random_curves
from trajrobust.predictor import DefendedPredictor
from trajrobust.train import FitContext, finetune, fit_stage, val_metrics_fn


@register_defense
class HeuristicAug(Defense):
    """Random smooth perturbations within the bound and limits. ``--defense heuristic-aug``."""

    name = "heuristic-aug"
    label = "Heuristic Aug."
    paper = PAPERS.ZHANG
    paper_order = 3
    requires = ("original",)  # defenses whose trained models this one starts from

    def __init__(self, p: float = 0.5, eps_m: float | None = None):
        self.p = float(p)
        self.eps_m = eps_m

    def config(self) -> dict[str, Any]:
        return {"p": self.p, "eps_m": self.eps_m}

    def fit(self, ctx: FitContext) -> torch.nn.Module:
        model = ctx.benign_model()
        eps = self.eps_m or ctx.preset.eval_attack.eps_m
        limits = ctx.train_set.limits

        def step(m, batch, epoch):
            gen = torch.Generator().manual_seed(step_seed(ctx.seed, epoch, batch, "heuristic-aug"))
            delta = smooth_random_curves(batch.size, batch.hist.shape[1], eps, gen).to(batch.hist)
            use = (torch.rand(batch.size, generator=gen) < self.p).to(batch.hist)
            applied, _ = feasible_perturbation(batch.hist, delta, batch.dt, eps, limits)
            return augmented_loss(m, batch, applied, use)

        tc = ctx.preset.train
        return fit_stage(ctx, model, "heuristic-aug", step, epochs=tc.adv_epochs, **finetune(ctx),
                         eval_fn=val_metrics_fn(ctx, lambda mm: DefendedPredictor(mm, self)))
