"""FDE attack: maximise the squared final displacement of the top mode (Zhang et al. 2022, extra).

Zhang et al., CVPR 2022 (https://arxiv.org/abs/2201.05057), code ``attack/loss.py`` ``fde``. Not
in the SSAT paper's tables (ours, extra); judged by ADE like the ADE attack (docs/METHOD.md §3).
"""

from __future__ import annotations

import torch

from trajrobust import metrics
from trajrobust.api import Attack, Truth, register_attack


@register_attack
class FDEAttack(Attack):
    """Maximise the squared final displacement ||p_T - s_T||^2 (top mode p, truth s).

    Judged by ADE (``metric``); success = ADE up by more than tau. Defaults: ``step_scale = 0.1``
    (Zhang divides the step by 10 for ade/fde). Shapes: ``pred`` (B, T_fut, 2) -> (B,).

    Usage::

        res = run_attack(predictor, batch, FDEAttack(), preset.eval_attack, limits, seed=0)
    """

    name = "fde"
    step_scale = 0.1
    metric_name = "ade"
    metric_sign = 1.0

    def objective(self, pred: torch.Tensor, truth: Truth) -> torch.Tensor:
        return (pred[:, -1] - truth.fut[:, -1].to(pred.dtype)).square().sum(-1)

    def metric(self, pred: torch.Tensor, truth: Truth) -> torch.Tensor:
        return metrics.ade(pred, truth.fut.to(pred.dtype))
