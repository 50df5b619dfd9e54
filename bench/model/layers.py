"""Building blocks of the LaneGCN-style predictor (Liang et al., ECCV 2020, "Learning Lane Graph
Representations for Motion Forecasting"; https://github.com/uber-research/LaneGCN).

LaneGCN normalises with GroupNorm(1 group); on (N, C) features that is LayerNorm over channels,
which is what we use for the linear layers.
"""

from __future__ import annotations

import torch
from torch import nn


class Linear(nn.Module):
    """Linear -> LayerNorm -> ReLU (``act=False`` drops the ReLU)."""

    def __init__(self, n_in: int, n_out: int, act: bool = True):
        super().__init__()
        self.linear = nn.Linear(n_in, n_out, bias=False)
        self.norm = nn.LayerNorm(n_out)
        self.act = act

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.norm(self.linear(x))
        return torch.relu(x) if self.act else x


class LinearRes(nn.Module):
    """Two Linear+Norm layers with a residual connection (LaneGCN's LinearRes)."""

    def __init__(self, n_in: int, n_out: int):
        super().__init__()
        self.l1 = Linear(n_in, n_out)
        self.l2 = Linear(n_out, n_out, act=False)
        self.skip = None if n_in == n_out else Linear(n_in, n_out, act=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        out = self.l2(self.l1(x))
        return torch.relu(out + (x if self.skip is None else self.skip(x)))


class Res1d(nn.Module):
    """Residual 1-D convolution block over time (LaneGCN's Res1d)."""

    def __init__(self, n_in: int, n_out: int, stride: int = 1, kernel: int = 3):
        super().__init__()
        pad = (kernel - 1) // 2
        self.conv1 = nn.Conv1d(n_in, n_out, kernel, stride=stride, padding=pad, bias=False)
        self.conv2 = nn.Conv1d(n_out, n_out, kernel, padding=pad, bias=False)
        self.bn1 = nn.GroupNorm(1, n_out)
        self.bn2 = nn.GroupNorm(1, n_out)
        self.down = None
        if stride != 1 or n_in != n_out:
            self.down = nn.Sequential(nn.Conv1d(n_in, n_out, 1, stride=stride, bias=False), nn.GroupNorm(1, n_out))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        out = torch.relu(self.bn1(self.conv1(x)))
        out = self.bn2(self.conv2(out))
        return torch.relu(out + (x if self.down is None else self.down(x)))


def pairs_within(a_ctrs: torch.Tensor, a_mask: torch.Tensor, b_ctrs: torch.Tensor, b_mask: torch.Tensor,
                 dist_m: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Flat index pairs (i into B*Na, j into B*Nb) of items of one scenario closer than ``dist_m``.

    Chosen without gradient (a selection is piecewise constant); distances that feed the
    network are recomputed differentiably from the pairs.
    """
    with torch.no_grad():
        d = torch.cdist(a_ctrs, b_ctrs)  # (B, Na, Nb)
        ok = (d <= dist_m) & a_mask[:, :, None] & b_mask[:, None, :]
        bi, i, j = ok.nonzero(as_tuple=True)
    return bi * a_ctrs.shape[1] + i, bi * b_ctrs.shape[1] + j


class Att(nn.Module):
    """LaneGCN's distance-aware attention: context items within a radius update the agents.

    For each pair (agent i, context j): MLP([dist_emb(c_i - c_j), query(a_i), ctx_j]) is summed
    into agent i, then Norm, ReLU, Linear and a residual connection.
    """

    def __init__(self, n_agt: int, n_ctx: int):
        super().__init__()
        self.dist = nn.Sequential(nn.Linear(2, n_ctx), nn.ReLU(inplace=True), Linear(n_ctx, n_ctx))
        self.query = Linear(n_agt, n_ctx)
        self.ctx = nn.Sequential(Linear(3 * n_ctx, n_agt), nn.Linear(n_agt, n_agt, bias=False))
        self.agt = nn.Linear(n_agt, n_agt, bias=False)
        self.norm = nn.LayerNorm(n_agt)
        self.linear = Linear(n_agt, n_agt, act=False)

    def forward(self, agts: torch.Tensor, agt_ctrs: torch.Tensor, ctx: torch.Tensor, ctx_ctrs: torch.Tensor,
                hi: torch.Tensor, wi: torch.Tensor) -> torch.Tensor:
        """agts (Na, C), agt_ctrs (Na, 2), ctx (Nc, C), ctx_ctrs (Nc, 2); pairs (hi, wi)."""
        res = agts
        out = self.agt(agts)
        if hi.numel():
            # index_select, not x[idx]: the backward of tensor indexing on a CPU adds the gradients of
            # repeated indices in an order that depends on thread timing (PyTorch lists it as
            # non-deterministic; index_select adds in index order): two threads under load trained
            # different weights in every process
            d = self.dist(agt_ctrs.index_select(0, hi) - ctx_ctrs.index_select(0, wi))
            q = self.query(agts.index_select(0, hi))
            c = self.ctx(torch.cat([d, q, ctx.index_select(0, wi)], dim=1))
            out = out.index_add(0, hi, c)
        out = self.linear(torch.relu(self.norm(out)))
        return torch.relu(out + res)


class GraphFuse(nn.Module):
    """LaneGCN's lane-graph convolution: per relation (pre_k, suc_k, left, right) a linear map
    from the related node, summed, then Norm/ReLU/Linear with a residual, ``layers`` times."""

    def __init__(self, width: int, relations: list[str], layers: int):
        super().__init__()
        self.relations = relations
        self.layers = nn.ModuleList()
        for _ in range(layers):
            m = nn.ModuleDict({"ctr": nn.Linear(width, width, bias=False), "norm": nn.LayerNorm(width),
                               "ctr2": Linear(width, width, act=False)})
            m["rel"] = nn.ModuleDict({r: nn.Linear(width, width, bias=False) for r in relations})
            self.layers.append(m)

    def forward(self, feat: torch.Tensor, edges: dict[str, torch.Tensor]) -> torch.Tensor:
        res = feat
        for m in self.layers:
            temp = m["ctr"](feat)
            for r in self.relations:
                e = edges.get(r)
                if e is not None and e.shape[1]:
                    temp = temp.index_add(0, e[0], m["rel"][r](feat.index_select(0, e[1])))  # see Att
            feat = m["ctr2"](torch.relu(m["norm"](temp)))
            feat = torch.relu(feat + res)
            res = feat
        return feat
