"""The SSAT training steps shared by `ssat-benign`, `ssat`, `mixup-ssat` and `unsup-ssat`
(the SSAT paper's Algorithm 1; docs/METHOD.md §5).

One step = the discriminator step (Eq. 4, discriminators only) then the main step on
L_traj + lambda_G * L_G (Eq. 3, non-saturating, over F and G) + lambda_semi * L_semi (Eq. 5,
masked by each label, weighted per sample), the main optimiser holding F, G and R only.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from trajrobust.api import Defense, ScenarioSet
from trajrobust.batch import Batch
from trajrobust.defenses.adversarial import attack_training_batch, step_seed
from trajrobust.model.loss import loss_options, trajectory_loss
from trajrobust.model.ssat import (LOGNORMAL_MU, LOGNORMAL_SIGMA, SSATModel, discriminator_loss, generator_loss,
                                   semi_supervised_loss)
from trajrobust.predictor import DefendedPredictor
from trajrobust.train import FitContext, ParamGroup, batches, finetune, fit_stage, val_metrics_fn


@dataclass(frozen=True)
class SSATOptions:
    lambda_g: float = 0.1  # weight of the generator (distribution) loss (ours)
    lambda_semi: float = 1.0  # weight of the semi-supervised loss (ours)
    flip_weight: float = 5.0  # L_semi weight where the attacked lateral class is wrong (ours)
    tau: float = 0.5  # attack success threshold in metres (ours)
    semi: bool = True  # False = Unsup-SSAT
    lon_prior: str = "refit"  # "refit" on labelled headways (ours) | "paper" (mu 0.0682, sigma 0.647)
    mixup: str = "none"  # "none" | "input" (lambda ~ Beta(a, a) on x) | "ratio" (r adversarial : 1 benign)
    mixup_ratio: float = 2.0  # the paper's "mixup ratio 2": Beta's alpha, or r in the ratio reading
    benign_weight: float = 0.0  # (ours) adversarial stage: + W x trajectory loss on the benign batch
    # (ours) AAE stage: the decoder, started from the trained head, learns at the new layers' rate
    # ("new": its input, the latent, is new) or at the fine-tuning rate with the extractor ("finetune")
    decoder_rate: str = "new"
    # (ours) weight of the smooth-L1 term on the decoder's highest-scored mode (trajectory_loss's
    # top1_weight; None = the predictor's own, LaneGCN: 0). The decoder R starts from the trained
    # head but is fed a new input, the latent: under winner-takes-all some modes lose every
    # scenario, drift tens of metres off, and keep scores that make them the top-1 (quick, AVX-512
    # kernels: validation ADE 4.6 m against minADE6 0.95 and Original's 1.69). This term trains the
    # mode the scores pick, so the top-1 is never an untrained mode (docs/METHOD.md §5)
    top1_weight: float | None = 1.0

    def __post_init__(self) -> None:
        w = self.top1_weight
        if w is not None and (isinstance(w, bool) or not isinstance(w, (int, float)) or not math.isfinite(w) or w < 0):
            raise ValueError(f"SSAT option top1_weight must be a finite number >= 0 or null (the predictor's own), "
                             f"got {w!r}")
        if w is not None:
            object.__setattr__(self, "top1_weight", float(w))  # 1 and 1.0 are one configuration (one key)

    def to_json(self) -> dict[str, Any]:
        return dict(self.__dict__)

    def loss_options(self, cfg: Any) -> dict[str, float]:
        """``trajectory_loss``'s options for the decoder R: the model's, with :attr:`top1_weight`."""
        out = loss_options(cfg)
        if self.top1_weight is not None:
            out["top1_weight"] = float(self.top1_weight)
        return out


def fit_priors(model: SSATModel, train: ScenarioSet, lon_prior: str) -> dict[str, float]:
    """z_lat prior = labelled class frequencies (uniform where none); z_lon prior refit to the
    labelled headways (log-normal MLE) or the paper's Argoverse 1 fit."""
    labels = np.array([s.lat_label for s in train.scenarios])
    counts = np.array([(labels == c).sum() for c in range(3)], float)
    probs = counts / counts.sum() if counts.sum() > 0 else np.full(3, 1 / 3)
    hw = np.array([s.headway_s for s in train.scenarios], float)
    hw = hw[np.isfinite(hw) & (hw > 0)]
    if lon_prior == "refit" and len(hw) >= 10:
        mu, sigma = float(np.log(hw).mean()), float(np.log(hw).std() + 1e-6)
    elif lon_prior in ("refit", "paper"):
        mu, sigma = LOGNORMAL_MU, LOGNORMAL_SIGMA
    else:
        raise ValueError(f"lon_prior must be 'refit' or 'paper', not {lon_prior!r}")
    model.priors.set(mu, sigma, probs)
    return {"lon_mu": mu, "lon_sigma": sigma, **{f"lat_p{c}": float(p) for c, p in enumerate(probs)}}


def ssat_update(model: SSATModel, d_opt: torch.optim.Optimizer, batch: Batch, hist: torch.Tensor,
                opts: SSATOptions, semi_weights: torch.Tensor | None, gen: torch.Generator) -> dict[str, torch.Tensor]:
    """Discriminator step now; returns the main loss (F, G, R) for the caller's optimiser."""
    pred = model(batch, hist)
    ld, acc = discriminator_loss(model, pred, gen)
    d_opt.zero_grad(set_to_none=True)
    ld.backward()
    d_opt.step()
    lt = trajectory_loss(pred, batch.fut, batch.has_fut, **opts.loss_options(model.cfg))
    lg = generator_loss(model, pred)
    total = lt["total"] + opts.lambda_g * lg
    out = {"traj": lt["total"].detach(), "gen": lg.detach(), "disc": ld.detach(),
           **{f"disc_acc_{k}": torch.tensor(v) for k, v in acc.items()}}
    if opts.semi:
        ls = semi_supervised_loss(pred, batch.lat_label, batch.headway, semi_weights)
        total = total + opts.lambda_semi * ls["semi"]
        out.update({k: v.detach() for k, v in ls.items()})
    out["total"] = total
    return out


def latent_val_fn(ctx: FitContext, defense: Defense):
    """Validation ADE plus z_lat accuracy and z_lon error on labelled validation scenarios."""
    base = val_metrics_fn(ctx, lambda m: DefendedPredictor(m, defense))

    def run(model: SSATModel) -> dict[str, float]:
        out = base(model)
        correct = n_lat = 0
        err = []
        for _, b in batches(ctx.val_set, ctx.preset.eval_batch_size, ctx.num_scales, device=ctx.device):
            e = model(b, b.hist).extras
            lab = b.lat_label >= 0
            correct += int((e["z_lat"].argmax(-1)[lab] == b.lat_label[lab]).sum())
            n_lat += int(lab.sum())
            hw = torch.isfinite(b.headway)
            err.append((e["z_lon"][hw] - b.headway[hw]).abs())
        out["val_z_lat_acc"] = correct / n_lat if n_lat else float("nan")
        out["val_z_lon_mae"] = float(torch.cat(err).mean()) if err and torch.cat(err).numel() else float("nan")
        return out
    return run


def fit_benign_aae(ctx: FitContext, defense: Defense, opts: SSATOptions) -> SSATModel:
    """SSAT's benign stage: the AAE head on the trained LaneGCN extractor, fine-tuned on benign
    data with all four losses (L_semi dropped when ``opts.semi`` is False)."""
    model: SSATModel = ctx.build_model()  # the defense's network: SSAT's head on the predictor
    model.load_pretrained(ctx.benign_model())
    fit_priors(model, ctx.train_set, opts.lon_prior)
    tc = ctx.preset.train
    d_opt = torch.optim.Adam(model.discriminator_parameters(), lr=tc.lr)
    # the new latent layers (encoder G, the decoder's input layer) learn at half the benign start
    # rate, and so does the decoder R (started from the trained head, but fed a new input); the
    # pretrained extractor F at the fine-tuning rate, frozen while the latent layers warm up
    if opts.decoder_rate not in ("new", "finetune"):
        raise ValueError(f"decoder_rate must be 'new' or 'finetune', not {opts.decoder_rate!r}")
    fast = [*model.new_parameters(), *(model.decoder.parameters() if opts.decoder_rate == "new" else [])]
    slow = [*model.extractor.parameters(), *(model.decoder.parameters() if opts.decoder_rate == "finetune" else [])]
    groups = [ParamGroup(fast, tc.lr * 0.5), ParamGroup(slow, tc.aae_lr, frozen_epochs=tc.aae_warmup_epochs)]

    def step(m, batch, epoch):
        gen = torch.Generator().manual_seed(step_seed(ctx.seed, epoch, batch, "prior"))
        return ssat_update(m, d_opt, batch, batch.hist, opts, None, gen)

    return fit_stage(ctx, model, "aae-benign" + ("" if opts.semi else "-unsup"), step, epochs=tc.aae_benign_epochs,
                     lr=tc.lr * 0.5, groups=groups, schedule=tc.finetune_decay, extra_optimizers={"disc": d_opt},
                     eval_fn=latent_val_fn(ctx, defense))


def fit_adversarial_ssat(ctx: FitContext, defense: Defense, model: SSATModel, opts: SSATOptions) -> SSATModel:
    """Algorithm 1: attack each batch (eval mode), keep successful samples, weight L_semi by
    ``flip_weight`` where the attacked z_lat class differs from the label, update."""
    # the discriminators keep up with the encoder at ten times the fine-tuning rate (ours)
    d_opt = torch.optim.Adam(model.discriminator_parameters(), lr=10 * ctx.preset.train.finetune_lr)

    def step(m, batch, epoch):
        adv = attack_training_batch(ctx, m, defense, batch, epoch, opts.tau)
        idx = adv.success.nonzero(as_tuple=True)[0]
        zero = batch.hist.new_zeros(())
        if idx.numel() == 0:
            out = {"total": zero, "flip_rate": zero, **adv.logged()}
            if opts.benign_weight:  # as standard-at: the benign term does not need a successful attack
                benign = trajectory_loss(m(batch, batch.hist), batch.fut, batch.has_fut, **opts.loss_options(m.cfg))
                out["total"] = opts.benign_weight * benign["total"]
            return out
        gen = torch.Generator().manual_seed(step_seed(ctx.seed, epoch, batch, "prior"))
        hist = adv.adv_hist[idx]
        sub = batch.select(idx)
        attacked_cls = adv.pred_adv.extras["z_lat"].argmax(-1)[idx]
        labelled = sub.lat_label >= 0
        flipped = labelled & (attacked_cls != sub.lat_label)
        if opts.mixup == "input":
            # x = lam * x_adv + (1 - lam) * x_benign, lam ~ Beta(a, a) per sample (= lam * delta)
            lam = _beta(gen, opts.mixup_ratio, idx.numel()).to(hist)
            hist = lam[:, None, None] * hist + (1 - lam[:, None, None]) * sub.hist
        elif opts.mixup == "ratio":
            # r adversarial samples to 1 benign one: add ceil(n / r) benign samples of the batch
            n_benign = max(1, math.ceil(idx.numel() / opts.mixup_ratio))
            pick = torch.randperm(batch.size, generator=gen)[:n_benign].to(idx.device)
            sub = batch.select(torch.cat([idx, pick]))
            hist = torch.cat([hist, batch.hist[pick]])
            flipped = torch.cat([flipped, torch.zeros_like(pick, dtype=torch.bool)])
        elif opts.mixup != "none":
            raise ValueError(f"mixup must be none, input or ratio, not {opts.mixup!r}")
        weights = None
        if opts.semi:
            weights = torch.where(flipped, torch.full_like(hist[:, 0, 0], opts.flip_weight),
                                  torch.ones_like(hist[:, 0, 0]))
        out = ssat_update(m, d_opt, sub, hist, opts, weights, gen)
        if opts.benign_weight:
            benign = trajectory_loss(m(batch, batch.hist), batch.fut, batch.has_fut, **opts.loss_options(m.cfg))
            out["total"] = out["total"] + opts.benign_weight * benign["total"]
            out["benign"] = benign["total"].detach()
        n_lab = int(labelled.sum())
        out.update(adv.logged())
        out["flip_rate"] = torch.tensor(float(flipped[: idx.numel()].sum()) / n_lab if n_lab else 0.0)
        return out

    tc = ctx.preset.train
    stage = f"{defense.name}-{ctx.train_attack.name}"
    return fit_stage(ctx, model, stage, step, epochs=tc.adv_epochs, **finetune(ctx), params=model.main_parameters(),
                     extra_optimizers={"disc": d_opt}, eval_fn=latent_val_fn(ctx, defense))


def _beta(gen: torch.Generator, alpha: float, n: int) -> torch.Tensor:
    """Beta(alpha, alpha) samples, reproducible from a seeded generator (torch's Beta sampler
    takes no generator, so numpy's is seeded from it)."""
    rng = np.random.default_rng(int(torch.randint(0, 2**62, (1,), generator=gen)))
    return torch.as_tensor(rng.beta(alpha, alpha, size=n), dtype=torch.float)
