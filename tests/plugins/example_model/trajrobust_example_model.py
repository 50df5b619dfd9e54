"""Example predictor plugin: a map-free GRU encoder-decoder over the target's own history.

A model implements ``trajrobust.api.Model``: build from the preset's ``ModelConfig`` (here only
``width`` and ``num_modes``), predict K trajectories and scores in the batch's anchor-relative world
frame from a ``hist`` that stays differentiable, and declare ``feature_dim`` (the tensor SSAT's head
may sit on; the encoder's last state here) and ``uses_map``. The training loss defaults to
LaneGCN's best-of-K loss. ``trajrobust.model.contract.check_model("gru-seq2seq")`` checks it.
"""

from __future__ import annotations

import torch
from torch import nn

from trajrobust.api import Model, Prediction, register_model
from trajrobust.model.lanegcn import frame_from_history, to_local, to_world


@register_model
class GRUSeq2Seq(Model):
    """Map-free GRU encoder-decoder (example plugin)."""

    name = "gru-seq2seq"
    code_version = "gru-seq2seq-1"
    uses_map = False

    def __init__(self, cfg, t_hist: int, t_fut: int):
        super().__init__()
        self.cfg, self.t_fut, self.k = cfg, t_fut, int(cfg.num_modes)
        self.feature_dim = int(cfg.width)
        self.encoder = nn.GRU(2, self.feature_dim, batch_first=True)
        self.heads = nn.Linear(self.feature_dim, self.k * t_fut * 2)  # per-step displacements, per mode
        self.score = nn.Linear(self.feature_dim, self.k)

    def features(self, batch, hist=None):
        hist = batch.hist if hist is None else hist
        origin, u = frame_from_history(hist, batch.heading)
        local = to_local(hist, origin, u)
        steps = torch.diff(local, dim=1, prepend=local[:, :1])
        _, h = self.encoder(steps)
        return h[-1], (origin, u)

    def forward(self, batch, hist=None) -> Prediction:
        feat, (origin, u) = self.features(batch, hist)
        steps = self.heads(feat).view(-1, self.k, self.t_fut, 2)
        return Prediction(traj=to_world(torch.cumsum(steps, dim=2), origin, u), scores=self.score(feat))
