"""Longitudinal-back attack: shift the predicted trajectory backward (Zhang et al.'s "rear"; extra).

Zhang et al., CVPR 2022 (https://arxiv.org/abs/2201.05057), code ``attack/loss.py``
``vertical_distance`` with goal "rear". Not in the SSAT paper's tables (ours, extra).
"""

from __future__ import annotations

import torch

from trajrobust import metrics
from trajrobust.api import Attack, Truth, register_attack


@register_attack
class LongitudinalBackAttack(Attack):
    """Maximise the mean deviation backward, -(1/T) sum_t (p_t - s_t) . u_t.

    Sign convention: ``metric`` is the signed longitudinal deviation (positive = ahead) and
    ``metric_sign = -1``: success = the deviation moved back (decreased) by more than tau.
    Defaults: ``step_scale = 1.0``. Shapes: ``pred`` (B, T_fut, 2) -> (B,).

    Usage::

        res = run_attack(predictor, batch, LongitudinalBackAttack(), preset.eval_attack, limits, seed=0)
    """

    name = "longitudinal-back"
    step_scale = 1.0
    metric_name = "longitudinal"
    metric_sign = -1.0

    def objective(self, pred: torch.Tensor, truth: Truth) -> torch.Tensor:
        return -metrics.longitudinal(pred, truth)

    def metric(self, pred: torch.Tensor, truth: Truth) -> torch.Tensor:
        return metrics.longitudinal(pred, truth)
