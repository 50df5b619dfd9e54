"""The smoothed predictor of docs/CERTIFIED.md: any registered predictor and defense, its input the
target's observed history plus Gaussian noise, its output the per-coordinate median (or clamped
mean) of the top-1 trajectories of N noisy forward passes.

The noise is added where the attack perturbs: to ``hist`` in the batch's anchor-relative world frame
(``DefendedPredictor(batch, hist)``), before the defense's own preprocessing and the model's frame.
Each scenario's noise comes from a generator keyed by (seed, scenario id, purpose), so a result does
not depend on batch size or order, and the attacker's, the certificate's and the check's noise are
independent draws.
"""

from __future__ import annotations

from typing import Any, Sequence

import torch

from trajrobust.api import Prediction
from trajrobust.batch import Batch
from trajrobust.hashing import stable_hash

AGGREGATES = ("median", "mean")


def noise_seed(seed: int, scenario_id: str, purpose: str) -> int:
    key = {"certify_noise": int(seed), "scenario": str(scenario_id), "purpose": purpose}
    return int(stable_hash(key), 16) & (2**62 - 1)


def keyed_noise(scenario_ids: Sequence[str], samples: int, t_hist: int, sigma_m: float, seed: int, purpose: str,
                dtype: torch.dtype = torch.float32, device: torch.device | str = "cpu") -> torch.Tensor:
    """(B, N, Th, 2) Gaussian noise of scale ``sigma_m``, each scenario's from its own keyed generator."""
    g = torch.Generator()
    out = torch.empty((len(scenario_ids), samples, t_hist, 2), dtype=torch.float64)
    for i, sid in enumerate(scenario_ids):
        g.manual_seed(noise_seed(seed, sid, purpose))
        out[i] = torch.randn((samples, t_hist, 2), generator=g, dtype=torch.float64)
    return (out * float(sigma_m)).to(dtype=dtype, device=device)


def noisy_top1(predictor: Any, batch: Batch, hist: torch.Tensor, noise: torch.Tensor, chunk_rows: int = 1024,
               grad: bool = False) -> torch.Tensor:
    """(B, N, Tf, 2) the top-1 trajectory of ``predictor`` at ``hist + noise[:, j]`` for every sample j,
    the B x N rows batched ``chunk_rows`` at a time (``grad``: differentiable in ``hist``)."""
    b, n = noise.shape[:2]
    rows = torch.arange(b, device=hist.device).repeat_interleave(n)
    x = (hist[:, None] + noise.to(hist.dtype)).reshape(b * n, *hist.shape[1:])
    step = max(int(chunk_rows), 1)
    parts = []
    with torch.set_grad_enabled(grad):
        for s in range(0, b * n, step):
            idx = rows[s:s + step]
            parts.append(predictor(batch.select(idx), x[s:s + step]).top())
    return torch.cat(parts).reshape(b, n, *parts[0].shape[1:])


def aggregate(samples: torch.Tensor, how: str, clamp: tuple[torch.Tensor, torch.Tensor] | None = None) -> torch.Tensor:
    """(B, N, Tf, 2) -> (B, Tf, 2): per coordinate the median of the N samples (the midpoint of the
    two middle values for even N), or the mean of the samples clamped to ``clamp`` = (low, high),
    each (B, 1, 1, 1) or broadcastable."""
    if how == "median":
        return torch.quantile(samples.double(), 0.5, dim=1).to(samples.dtype)
    if how == "mean":
        if clamp is None:
            raise ValueError("the clamped mean needs its clamp range")
        return torch.maximum(torch.minimum(samples, clamp[1]), clamp[0]).mean(1)
    raise ValueError(f"unknown aggregate {how!r}; valid: {', '.join(AGGREGATES)}")


class SmoothedPredictor:
    """``smoothed(batch, hist)``: a :class:`Prediction` with one mode, the aggregated top-1 trajectory
    of ``base`` (a :class:`~trajrobust.predictor.DefendedPredictor`) under ``samples`` noise draws of
    scale ``sigma_m``. ``clamp_m``: the clamped mean's half-width around the batch's anchor (the
    benign last observed position, which no attack moves: the frame every perturbation is added in).
    ``purpose`` keys the noise; a new purpose, new draws."""

    def __init__(self, base: Any, sigma_m: float, samples: int, *, how: str = "median", seed: int = 0,
                 clamp_m: float | None = None, purpose: str = "predict", chunk_rows: int = 1024):
        if how not in AGGREGATES:
            raise ValueError(f"unknown aggregate {how!r}; valid: {', '.join(AGGREGATES)}")
        if not (sigma_m > 0 and samples >= 1):
            raise ValueError(f"smoothing needs sigma > 0 and at least one sample, got {sigma_m!r}, {samples!r}")
        if how == "mean" and not (clamp_m is not None and clamp_m > 0):
            raise ValueError("the clamped mean needs clamp_m > 0 metres")
        self.base, self.sigma_m, self.samples, self.how = base, float(sigma_m), int(samples), how
        self.seed, self.clamp_m, self.purpose, self.chunk_rows = int(seed), clamp_m, purpose, int(chunk_rows)

    def draws(self, batch: Batch, hist: torch.Tensor, purpose: str | None = None, samples: int | None = None,
              grad: bool = False) -> torch.Tensor:
        """(B, N, Tf, 2) the base model's top-1 trajectories under this predictor's keyed noise."""
        noise = keyed_noise(batch.scenario_id, samples or self.samples, hist.shape[1], self.sigma_m, self.seed,
                            purpose or self.purpose, dtype=hist.dtype, device=hist.device)
        return noisy_top1(self.base, batch, hist, noise, self.chunk_rows, grad=grad)

    def clamp_range(self, like: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor] | None:
        if self.clamp_m is None:
            return None
        c = torch.tensor(float(self.clamp_m), dtype=like.dtype, device=like.device)
        return -c, c  # anchor-relative coordinates: the box is centred on the anchor

    def __call__(self, batch: Batch, hist: torch.Tensor | None = None) -> Prediction:
        hist = batch.hist if hist is None else hist
        draws = self.draws(batch, hist)
        top = aggregate(draws, self.how, self.clamp_range(draws))
        return Prediction(traj=top[:, None], scores=torch.zeros(top.shape[0], 1, dtype=top.dtype, device=top.device))

    def eval(self) -> "SmoothedPredictor":
        self.base.eval()
        return self
