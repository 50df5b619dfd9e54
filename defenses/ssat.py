"""SSAT: Semi-supervised Semantics-guided Adversarial Training (the paper's method, Sec. 3 and
Algorithm 1; docs/METHOD.md §5).

Starts from the shared benign AAE model (`ssat-benign`), then per batch: attack with the train
attack (model in eval mode), keep the samples whose attack succeeded, weight L_semi by
``flip_weight`` (default 5, ours) where the attacked lateral class (argmax of the attacked z_lat)
differs from the label, and update with L_D, L_G, L_semi and L_traj.

Options (``--option KEY=VALUE``): ``tau`` 0.5, ``flip_weight`` 5, ``lambda_g`` 0.1,
``lambda_semi`` 1.0, ``lon_prior`` refit|paper, ``top1_weight`` 1.0 (the decoder's top-1 term, ours).
"""

from __future__ import annotations

from typing import Any

import torch

from trajrobust.api import Defense, register_defense
from trajrobust.defenses import papers as PAPERS
from trajrobust.defenses.ssat_network import SSATNetwork
from trajrobust.defenses.ssat_training import SSATOptions, fit_adversarial_ssat
from trajrobust.train import FitContext


@register_defense
class SSAT(SSATNetwork, Defense):
    """SSAT (the paper's method). ``bench run --defense ssat --train-attack ade``."""

    name = "ssat"
    label = "SSAT"
    paper = PAPERS.SSAT
    paper_order = 6
    uses_labels = True
    without_at = "ssat-benign"
    in_at_tables = True
    requires = ("original", "ssat-benign")  # defenses whose trained models this one starts from
    uses_train_attack = True
    semi = True
    mixup = "none"

    def __init__(self, tau: float = 0.5, flip_weight: float = 5.0, lambda_g: float = 0.1, lambda_semi: float = 1.0,
                 lon_prior: str = "refit", mixup_ratio: float = 2.0, mixup: str | None = None,
                 label_free_benign: bool = False, benign_weight: float = 0.0, decoder_rate: str = "new",
                 top1_weight: float | None = 1.0):
        if float(benign_weight) < 0:
            raise ValueError(f"benign_weight must be >= 0, got {benign_weight!r}")
        self.opts = SSATOptions(tau=tau, flip_weight=flip_weight, lambda_g=lambda_g, lambda_semi=lambda_semi,
                                lon_prior=lon_prior, semi=self.semi, mixup=mixup or self.mixup,
                                mixup_ratio=mixup_ratio, benign_weight=float(benign_weight), decoder_rate=decoder_rate,
                                top1_weight=top1_weight)
        self.label_free_benign = bool(label_free_benign)

    def config(self) -> dict[str, Any]:
        return {**self.opts.to_json(), "label_free_benign": self.label_free_benign}

    def benign_options(self) -> dict[str, Any]:
        """Options of the shared `ssat-benign` model this defense starts from."""
        return {"label_free": self.label_free_benign, "lon_prior": self.opts.lon_prior,
                "lambda_g": self.opts.lambda_g, "lambda_semi": self.opts.lambda_semi,
                "decoder_rate": self.opts.decoder_rate, "top1_weight": self.opts.top1_weight}

    def required_options(self) -> dict[str, dict[str, Any]]:
        return {"ssat-benign": self.benign_options()}

    def fit(self, ctx: FitContext) -> torch.nn.Module:
        model = ctx.trained("ssat-benign", self.benign_options())
        return fit_adversarial_ssat(ctx, self, model, self.opts)
