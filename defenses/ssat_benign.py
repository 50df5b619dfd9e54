"""SSAT's benign stage on its own: the AAE model (LaneGCN extractor + semi-supervised adversarial
autoencoder) fine-tuned on benign data with all four losses, before any adversarial training.

It is the "without AT" model of SSAT and Unsup-SSAT in the paper's Tables 3-5, and the starting
point of `ssat`, `mixup-ssat` and `unsup-ssat`, which share it (trained once, cached).
Option ``label_free`` (default False) drops L_semi (the label-free benign stage, ours);
``top1_weight`` (default 1.0, ours) trains the decoder's highest-scored mode (SSATOptions).
"""

from __future__ import annotations

from typing import Any

import torch

from trajrobust.api import Defense, register_defense
from trajrobust.defenses import papers as PAPERS
from trajrobust.defenses.ssat_network import SSATNetwork
from trajrobust.defenses.ssat_training import SSATOptions, fit_benign_aae
from trajrobust.presets import AAE_TRAIN_FIELDS
from trajrobust.train import FitContext


@register_defense
class SSATBenign(SSATNetwork, Defense):
    """SSAT's AAE model after its benign stage (no adversarial training)."""

    name = "ssat-benign"
    label = "SSAT benign model"
    paper = PAPERS.SSAT
    paper_order = None
    uses_labels = True
    in_table2 = False
    helper = True
    requires = ("original",)  # defenses whose trained models this one starts from
    train_fields = AAE_TRAIN_FIELDS

    def __init__(self, label_free: bool = False, lon_prior: str = "refit", lambda_g: float = 0.1,
                 lambda_semi: float = 1.0, decoder_rate: str = "new",
                 top1_weight: float | None = 1.0):
        self.opts = SSATOptions(semi=not label_free, lon_prior=lon_prior, lambda_g=lambda_g, lambda_semi=lambda_semi,
                                decoder_rate=decoder_rate,
                                top1_weight=top1_weight)

    def config(self) -> dict[str, Any]:
        o = self.opts
        return {"label_free": not o.semi, "lon_prior": o.lon_prior, "lambda_g": o.lambda_g,
                "lambda_semi": o.lambda_semi, "decoder_rate": o.decoder_rate,
                "top1_weight": o.top1_weight}

    def fit(self, ctx: FitContext) -> torch.nn.Module:
        return fit_benign_aae(ctx, self, self.opts)
