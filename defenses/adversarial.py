"""Adversarial-training machinery shared by Standard AT and the SSAT family (Sec. 3.2 of the
paper, Algorithm 1 lines 4-6): attack a training batch with the train attack while the model is
in eval mode, and keep the samples whose attack succeeded.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from trajrobust.api import Defense, Prediction
from trajrobust.batch import Batch
from trajrobust.evaluate import truth_of
from trajrobust.hashing import stable_hash
from trajrobust.predictor import DefendedPredictor
from trajrobust.train import FitContext


@dataclass
class AttackedBatch:
    adv_hist: torch.Tensor  # (B, Th, 2) the attack's best feasible history
    success: torch.Tensor  # (B,) bool
    pred_adv: Prediction  # prediction on adv_hist in eval mode (no grad)
    deviation_m: torch.Tensor  # (B,) mean over frames of ||adv_hist - hist|| (the effective deviation)

    @property
    def success_rate(self) -> float:
        return float(self.success.float().mean())

    def logged(self) -> dict[str, torch.Tensor]:
        """The train-time attack's per-batch figures every adversarial step returns (averaged per
        epoch by ``fit_stage``, logged to MLflow and printed): success rate, mean effective deviation."""
        return {"success_rate": torch.tensor(self.success_rate),
                "attack_deviation_m": self.deviation_m.double().mean().float()}


def step_seed(seed: int, epoch: int, batch: Batch, salt: str = "") -> int:
    """A seed for one training step, from the run seed, the epoch and the batch's first scenario,
    so a resumed run draws exactly what an uninterrupted one would."""
    return int(stable_hash({"seed": seed, "epoch": epoch, "first": batch.scenario_id[0], "salt": salt}), 16) % (2**62)


def attack_training_batch(ctx: FitContext, model: torch.nn.Module, defense: Defense, batch: Batch,
                          epoch: int, tau_m: float = 0.5) -> AttackedBatch:
    """Attack ``batch`` with the context's train attack (model in eval mode, restored after)."""
    from trajrobust.attacks.pgd import attack_success, run_attack

    if ctx.train_attack is None:
        raise ValueError(f"defense {defense.name!r} trains under an attack but none was given")
    was_training = model.training
    predictor = DefendedPredictor(model, defense)
    predictor.eval()
    truth = truth_of(batch)
    res = run_attack(predictor, batch, ctx.train_attack, ctx.train_budget, ctx.train_set.limits,
                     seed=step_seed(ctx.seed, epoch, batch, "attack"), truth=truth)
    with torch.no_grad():
        pb = predictor(batch, batch.hist)
        pa = predictor(batch, res.adv_hist)
        mb = ctx.train_attack.metric(pb.top().double(), truth)
        ma = ctx.train_attack.metric(pa.top().double(), truth)
        success = attack_success(ctx.train_attack, mb, ma, tau=tau_m) & batch.has_fut
    model.train(was_training)
    deviation = torch.linalg.vector_norm(res.delta, dim=-1).mean(-1)
    return AttackedBatch(adv_hist=res.adv_hist.detach(), success=success, pred_adv=pa, deviation_m=deviation)
