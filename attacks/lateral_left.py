"""Lateral-left attack: shift the predicted trajectory to the left (Zhang et al.'s "left"; extra).

Zhang et al., CVPR 2022 (https://arxiv.org/abs/2201.05057), code ``attack/loss.py``
``horizonal_distance`` with goal "left". Not in the SSAT paper's tables (ours, extra).
"""

from __future__ import annotations

import torch

from trajrobust import metrics
from trajrobust.api import Attack, Truth, register_attack


@register_attack
class LateralLeftAttack(Attack):
    """Maximise the mean deviation to the left, -(1/T) sum_t (p_t - s_t) . n_t.

    Sign convention: ``metric`` is the signed lateral deviation (positive = right, as in the tables)
    and ``metric_sign = -1``: success = the deviation moved left (decreased) by more than tau.
    Defaults: ``step_scale = 1.0``. Shapes: ``pred`` (B, T_fut, 2) -> (B,).

    Usage::

        res = run_attack(predictor, batch, LateralLeftAttack(), preset.eval_attack, limits, seed=0)
    """

    name = "lateral-left"
    step_scale = 1.0
    metric_name = "lateral"
    metric_sign = -1.0

    def objective(self, pred: torch.Tensor, truth: Truth) -> torch.Tensor:
        return -metrics.lateral(pred, truth)

    def metric(self, pred: torch.Tensor, truth: Truth) -> torch.Tensor:
        return metrics.lateral(pred, truth)
