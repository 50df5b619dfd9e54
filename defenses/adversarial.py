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
    # (B,) what the attack did to each forecast: top-1 ADE attacked minus benign (m), and the train
    # attack's own objective attacked minus benign (its metric: ADE, lateral or longitudinal, m)
    added_ade_m: torch.Tensor | None = None
    objective_gain: torch.Tensor | None = None

    @property
    def success_rate(self) -> float:
        return float(self.success.float().mean())

    def logged(self) -> dict[str, torch.Tensor]:
        """The train-time attack's per-batch figures every adversarial step returns (averaged per
        epoch by ``fit_stage``, logged to MLflow and printed): success rate, mean effective
        deviation, and what it did to the batch's forecasts (the success share alone saturates: a
        0.5 m bar is cleared by 90 % of attacks whatever the model)."""
        out = {"success_rate": torch.tensor(self.success_rate),
               "attack_deviation_m": self.deviation_m.double().mean().float()}
        if self.added_ade_m is not None and self.added_ade_m.numel():
            out["attack_added_ade_m"] = self.added_ade_m.double().mean().float()
        if self.objective_gain is not None and self.objective_gain.numel():
            out["attack_objective_gain"] = self.objective_gain.double().mean().float()
        return out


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
        ok = batch.has_fut
        ade_b = (pb.top().double() - batch.fut.double()).norm(dim=-1).mean(-1)
        ade_a = (pa.top().double() - batch.fut.double()).norm(dim=-1).mean(-1)
        added = (ade_a - ade_b)[ok]
        gain = float(ctx.train_attack.metric_sign) * (ma - mb)  # in the attacked direction, as success
        gain = gain[ok & torch.isfinite(gain)]
    model.train(was_training)
    deviation = torch.linalg.vector_norm(res.delta, dim=-1).mean(-1)
    return AttackedBatch(adv_hist=res.adv_hist.detach(), success=success, pred_adv=pa, deviation_m=deviation,
                         added_ade_m=added, objective_gain=gain)
