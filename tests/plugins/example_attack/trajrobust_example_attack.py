"""Example attack plugin: make the predictor believe the target is speeding up.

A third-party attack only states what to maximise and how success is read; the optimiser, the
bound eps and the physical limits are trajrobust's (``trajrobust.attacks.pgd.run_attack``). Check
it with ``trajrobust.attacks.contract.check_attack("speed-up")``.
"""

from __future__ import annotations

import torch

from trajrobust import metrics
from trajrobust.api import Attack, Truth, register_attack


@register_attack
class SpeedUpAttack(Attack):
    """Maximise the time-weighted forward deviation (1/T) sum_t (t/T) (p_t - s_t) . u_t.

    Weighting frame t by t/T rewards a deviation that grows along the horizon, i.e. a predicted
    speed above the true one rather than a constant offset. Sign convention: u_t is the true
    direction of travel (docs/METHOD.md §2), positive = ahead. Judged by the signed longitudinal
    deviation (``metric``); success = it moved forward by more than tau. Defaults:
    ``step_scale = 1.0``. Shapes: ``pred`` (B, T_fut, 2) -> (B,).

    Usage::

        res = run_attack(predictor, batch, SpeedUpAttack(), budget, limits, seed=0)
    """

    name = "speed-up"
    step_scale = 1.0
    metric_name = "longitudinal"
    metric_sign = 1.0

    def objective(self, pred: torch.Tensor, truth: Truth) -> torch.Tensor:
        t_fut = pred.shape[1]
        w = torch.arange(1, t_fut + 1, dtype=pred.dtype, device=pred.device) / t_fut
        along = ((pred - truth.fut.to(pred.dtype)) * truth.u.to(pred.dtype)).sum(-1)  # (B, T)
        return (along * w).mean(-1)

    def metric(self, pred: torch.Tensor, truth: Truth) -> torch.Tensor:
        return metrics.longitudinal(pred, truth)
