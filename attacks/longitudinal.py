"""Longitudinal attack: shift the predicted trajectory forward (SSAT paper's "Longitudinal attack").

Zhang et al., CVPR 2022 (https://arxiv.org/abs/2201.05057), code ``attack/loss.py``
``vertical_distance`` with goal "front"; docs/METHOD.md §2 for the directions.
"""

from __future__ import annotations

import torch

from trajrobust import metrics
from trajrobust.api import Attack, Truth, register_attack


@register_attack
class LongitudinalAttack(Attack):
    """Maximise the mean deviation ahead, (1/T) sum_t (p_t - s_t) . u_t.

    Sign convention: u_t = normalise(s_t - s_{t-1}) is the true direction of travel (s_0 = last
    observed benign position), so positive = ahead of the truth. The metric is the same signed
    deviation; success = it moved forward by more than tau.

    Defaults: ``step_scale = 1.0`` (effective step = the budget's, 0.1 in every preset).
    Shapes: ``pred`` (B, T_fut, 2) -> (B,).

    Usage::

        res = run_attack(predictor, batch, LongitudinalAttack(), preset.eval_attack, limits, seed=0)
    """

    name = "longitudinal"
    step_scale = 1.0
    metric_name = "longitudinal"
    metric_sign = 1.0

    def objective(self, pred: torch.Tensor, truth: Truth) -> torch.Tensor:
        return metrics.longitudinal(pred, truth)

    def metric(self, pred: torch.Tensor, truth: Truth) -> torch.Tensor:
        return metrics.longitudinal(pred, truth)
