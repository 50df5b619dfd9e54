"""Data-driven augmentation (the SSAT paper's "Data-driven Aug.", after Rebuffi et al. 2021):
an auxiliary trajectory autoencoder; augmented histories = decode(latent + Gaussian noise), kept
within the bound and the limits by the attacks' feasibility scaling.

The autoencoder encodes the target history in its own frame (the model's normalisation) to a
``latent_dim`` vector; noise is ``noise`` times the latent's per-dimension standard deviation
over the training split (ours). The predictor is then fine-tuned from the benign model for the
preset's adversarial epochs, each sample augmented with probability ``p`` (ours).
"""

from __future__ import annotations

from typing import Any

import torch
from torch import nn

from trajrobust.api import Defense, register_defense
from trajrobust.defenses import papers as PAPERS
from trajrobust.defenses.adversarial import step_seed
from trajrobust.defenses.transforms import augmented_loss, feasible_perturbation
from trajrobust.model.lanegcn import frame_from_history, to_local, to_world
from trajrobust.predictor import DefendedPredictor
from trajrobust.train import FitContext, batches, finetune, fit_stage, val_metrics_fn


class TrajectoryAE(nn.Module):
    """MLP autoencoder of a (T, 2) history in the target's frame."""

    def __init__(self, t_hist: int, latent_dim: int = 8, hidden: int = 64):
        super().__init__()
        self.enc = nn.Sequential(nn.Linear(2 * t_hist, hidden), nn.ReLU(), nn.Linear(hidden, latent_dim))
        self.dec = nn.Sequential(nn.Linear(latent_dim, hidden), nn.ReLU(), nn.Linear(hidden, 2 * t_hist))
        self.register_buffer("latent_std", torch.ones(latent_dim))

    def local(self, hist: torch.Tensor, heading: torch.Tensor):
        origin, u = frame_from_history(hist, heading)
        return to_local(hist, origin, u), (origin, u)

    def forward(self, local_hist: torch.Tensor) -> torch.Tensor:
        b, t, _ = local_hist.shape
        return self.dec(self.enc(local_hist.reshape(b, -1))).view(b, t, 2)


@register_defense
class DataAug(Defense):
    """Augmentation by a trajectory autoencoder with latent noise. ``--defense data-aug``."""

    name = "data-aug"
    label = "Data-driven Aug."
    paper = PAPERS.ZHANG
    paper_order = 4
    requires = ("original",)  # defenses whose trained models this one starts from

    def __init__(self, p: float = 0.5, noise: float = 1.0, latent_dim: int = 8, ae_epochs: int = 10):
        self.p, self.noise, self.latent_dim, self.ae_epochs = float(p), float(noise), int(latent_dim), int(ae_epochs)

    def config(self) -> dict[str, Any]:
        return {"p": self.p, "noise": self.noise, "latent_dim": self.latent_dim, "ae_epochs": self.ae_epochs}

    def fit(self, ctx: FitContext) -> torch.nn.Module:
        t_hist = ctx.train_set.t_hist
        ae = TrajectoryAE(t_hist, self.latent_dim).to(ctx.device)

        def ae_step(m, batch, epoch):
            local, _ = m.local(batch.hist, batch.heading)
            return {"total": nn.functional.smooth_l1_loss(m(local), local)}

        ae = fit_stage(ctx, ae, "trajectory-ae", ae_step, epochs=self.ae_epochs, lr=2e-3)
        ae.eval()
        with torch.no_grad():  # latent spread over the training split scales the noise
            zs = [ae.enc(ae.local(b.hist, b.heading)[0].reshape(b.size, -1))
                  for _, b in batches(ctx.train_set, 256, ctx.num_scales, device=ctx.device)]
            ae.latent_std.copy_(torch.cat(zs).std(dim=0).clamp_min(1e-6))
        for p in ae.parameters():
            p.requires_grad_(False)
        model = ctx.benign_model()
        eps = ctx.preset.eval_attack.eps_m
        limits = ctx.train_set.limits

        def step(m, batch, epoch):
            gen = torch.Generator().manual_seed(step_seed(ctx.seed, epoch, batch, "data-aug"))
            with torch.no_grad():
                local, (origin, u) = ae.local(batch.hist, batch.heading)
                z = ae.enc(local.reshape(batch.size, -1))
                z = z + self.noise * ae.latent_std * torch.randn(z.shape, generator=gen).to(z)
                aug = to_world(ae.dec(z).view_as(local), origin, u)
                applied, _ = feasible_perturbation(batch.hist, aug - batch.hist, batch.dt, eps, limits)
            use = (torch.rand(batch.size, generator=gen) < self.p).to(batch.hist)
            return augmented_loss(m, batch, applied, use)

        tc = ctx.preset.train
        return fit_stage(ctx, model, "data-aug", step, epochs=tc.adv_epochs, **finetune(ctx),
                         eval_fn=val_metrics_fn(ctx, lambda mm: DefendedPredictor(mm, self)))
