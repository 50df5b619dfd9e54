"""ADE attack: maximise the mean squared displacement of the top mode (Zhang et al. 2022).

Zhang et al., "On Adversarial Robustness of Trajectory Prediction for Autonomous Vehicles",
CVPR 2022 (https://arxiv.org/abs/2201.05057); code: AdvTrajectoryPrediction, ``attack/loss.py``
``ade``. The paper's "ADE attack" column (SSAT paper, Tables 1-5).
"""

from __future__ import annotations

import torch

from trajrobust import metrics
from trajrobust.api import Attack, Truth, register_attack


@register_attack
class ADEAttack(Attack):
    """Maximise the mean squared displacement (1/T) sum_t ||p_t - s_t||^2 (top mode p, truth s).

    The squared displacement is Zhang's objective (a smooth surrogate of ADE); the attack is judged
    by ADE itself (``metric``), success = ADE up by more than tau. Positions in metres, world frame.

    Defaults: ``step_scale = 0.1`` (Zhang divides the step by 10 for ade/fde), so with the preset
    budget's step 0.1 the effective step is 0.01. Bound, limits, restarts and early stop come from
    the shared optimiser (:func:`trajrobust.attacks.pgd.run_attack`).

    Shapes: ``pred`` (B, T_fut, 2) top-mode prediction; returns (B,).

    Usage::

        res = run_attack(predictor, batch, ADEAttack(), preset.eval_attack, limits, seed=0)
        ade_adv = ADEAttack().metric(predictor(batch, res.adv_hist).top(), truth)
    """

    name = "ade"
    step_scale = 0.1
    metric_name = "ade"
    metric_sign = 1.0

    def objective(self, pred: torch.Tensor, truth: Truth) -> torch.Tensor:
        return (pred - truth.fut.to(pred.dtype)).square().sum(-1).mean(-1)

    def metric(self, pred: torch.Tensor, truth: Truth) -> torch.Tensor:
        return metrics.ade(pred, truth.fut.to(pred.dtype))
