"""What every predictor returns: its modes and their scores (re-exported by :mod:`trajrobust.api`)."""

from __future__ import annotations

from dataclasses import dataclass, field

import torch


@dataclass
class Prediction:
    traj: torch.Tensor  # (B, K, Tf, 2) anchor-relative world frame, modes sorted by nothing
    scores: torch.Tensor  # (B, K) higher = more likely
    extras: dict[str, torch.Tensor] = field(default_factory=dict)  # e.g. SSAT latents

    def top(self) -> torch.Tensor:
        """(B, Tf, 2): the top-scoring mode, the one every metric and attack uses."""
        idx = self.scores.argmax(dim=1)
        return self.traj[torch.arange(self.traj.shape[0], device=self.traj.device), idx]
