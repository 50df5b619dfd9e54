"""Standard adversarial training on the final trajectories (the SSAT paper, Sec. 3.2.1;
"Standard AT" in Tables 2-5).

Starting from the benign `original` model, each training batch is attacked with the train attack
(model in eval mode); the model is then trained on the samples whose attack succeeded, with the
true future as target and the trajectory loss of Eq. 2 (plus LaneGCN's score loss).
Options: ``tau`` (success threshold, m; default 0.5); ``benign_weight`` W (ours; default 0, the
paper's Algorithm 1): the loss adds W times the trajectory loss on the benign batch.
"""

from __future__ import annotations

from typing import Any

import torch

from trajrobust.api import Defense, register_defense
from trajrobust.defenses import papers as PAPERS
from trajrobust.defenses.adversarial import attack_training_batch
from trajrobust.model.factory import model_loss
from trajrobust.predictor import DefendedPredictor
from trajrobust.train import FitContext, finetune, fit_stage, val_metrics_fn


@register_defense
class StandardAT(Defense):
    """Adversarial training on successful attacks. ``bench run --defense standard-at --train-attack ade``."""

    name = "standard-at"
    label = "Standard AT"
    paper = PAPERS.MADRY
    paper_order = 5
    without_at = "original"
    in_at_tables = True
    requires = ("original",)  # defenses whose trained models this one starts from
    uses_train_attack = True

    def __init__(self, tau: float = 0.5, benign_weight: float = 0.0):
        self.tau = float(tau)
        self.benign_weight = float(benign_weight)
        if self.benign_weight < 0:
            raise ValueError(f"benign_weight must be >= 0, got {benign_weight!r}")

    def config(self) -> dict[str, Any]:
        return {"tau": self.tau, "benign_weight": self.benign_weight}

    def fit(self, ctx: FitContext) -> torch.nn.Module:
        model = ctx.benign_model()

        def step(m, batch, epoch):
            adv = attack_training_batch(ctx, m, self, batch, epoch, self.tau)
            idx = adv.success.nonzero(as_tuple=True)[0]
            total = batch.hist.new_zeros(())
            out: dict[str, torch.Tensor] = {}
            if idx.numel():
                sub = batch.select(idx)
                out = model_loss(m, m(sub, adv.adv_hist[idx]), sub.fut, sub.has_fut)
                total = out["total"]
            if self.benign_weight:
                benign = model_loss(m, m(batch, batch.hist), batch.fut, batch.has_fut)
                total = total + self.benign_weight * benign["total"]
                out["benign"] = benign["total"].detach()
            return {**out, "total": total, **adv.logged()}

        tc = ctx.preset.train
        return fit_stage(ctx, model, f"standard-at-{ctx.train_attack.name}", step, epochs=tc.adv_epochs,
                         **finetune(ctx), eval_fn=val_metrics_fn(ctx, lambda mm: DefendedPredictor(mm, self)))
