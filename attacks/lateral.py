"""Lateral attack: shift the predicted trajectory to the right (SSAT paper's "Lateral attack").

Zhang et al., CVPR 2022 (https://arxiv.org/abs/2201.05057), code ``attack/loss.py``
``horizonal_distance`` with goal "right"; docs/METHOD.md §2 for the directions.
"""

from __future__ import annotations

import torch

from trajrobust import metrics
from trajrobust.api import Attack, Truth, register_attack


@register_attack
class LateralAttack(Attack):
    """Maximise the mean deviation to the right, (1/T) sum_t (p_t - s_t) . n_t.

    Sign convention: n_t = (u_t.y, -u_t.x) is the right normal of the true direction of travel
    u_t = normalise(s_t - s_{t-1}) (s_0 = last observed benign position, Zhang's backward
    difference), so positive = to the right. The metric is the same signed deviation; success =
    it moved right by more than tau. Scenarios without a direction of travel (``truth.dir_valid``
    False) have u = 0, hence objective 0 and no gradient.

    Defaults: ``step_scale = 1.0`` (effective step = the budget's, 0.1 in every preset).
    Shapes: ``pred`` (B, T_fut, 2) -> (B,).

    Usage::

        res = run_attack(predictor, batch, LateralAttack(), preset.eval_attack, limits, seed=0)
    """

    name = "lateral"
    step_scale = 1.0
    metric_name = "lateral"
    metric_sign = 1.0

    def objective(self, pred: torch.Tensor, truth: Truth) -> torch.Tensor:
        return metrics.lateral(pred, truth)

    def metric(self, pred: torch.Tensor, truth: Truth) -> torch.Tensor:
        return metrics.lateral(pred, truth)
