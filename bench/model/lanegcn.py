"""LaneGCN-style predictor (Liang et al. 2020) with the normalisation inside the forward pass.

Pipeline, as LaneGCN: ActorNet (1-D conv feature pyramid over each actor's history) ->
MapNet (lane-graph convolution over multi-scale predecessor/successor and left/right relations) ->
A2M (actor-to-lane) -> M2M (lane-to-lane) -> M2A (lane-to-actor) -> A2A (actor-to-actor) ->
K=6 mode regression head with LaneGCN's destination-aware scoring. Without a lane graph the map
stages are skipped (map-free).

Normalisation to the target's frame (origin = last observed position, rotation to the heading
of the last observed displacement, see :func:`frame_from_history`) is computed from the history
it is given, so an attack on world-frame positions goes through it, as in a deployed system.
Only the target's future is predicted (it is the only track with a labelled future everywhere).
"""

from __future__ import annotations

import torch
from torch import nn

from trajrobust.api import Model, Prediction, register_model
from trajrobust.batch import Batch
from trajrobust.model.layers import Att, GraphFuse, Linear, LinearRes, Res1d, pairs_within
from trajrobust.presets import ModelConfig

MODEL_CODE_VERSION = "lanegcn-2"  # bump when a change alters results: it is part of the run key (2: A2A for the target alone, gradients differ in the last bits)
#: code versions whose numbers agree (lanegcn-2's forward pass is bit-identical to lanegcn-1's, its
#: input gradients within 3e-7 relative): cards of either are ranked together (trajrobust.report.cards)
SAME_NUMBERS = (("lanegcn-1", "lanegcn-2"),)
FRAME_MIN_DISP_M = 0.5


def frame_from_history(hist: torch.Tensor, heading: torch.Tensor,
                       frames: int = 5) -> tuple[torch.Tensor, torch.Tensor]:
    """Differentiable frame (origin (B,2), unit heading (B,2)) from the target history.

    The displacement over the last ``frames`` frames (default 5) where it is longer than 0.5 m
    (scaled by ``(frames - 1) / 4`` for another ``frames``: the same speed), otherwise the
    dataset heading, otherwise the whole-history displacement, otherwise +x (the same rule as
    ``trajrobust.datasets.scenario.frame_heading``).
    """
    if frames < 2:
        raise ValueError(f"the frame's heading needs at least 2 frames, got {frames}")
    min_disp = FRAME_MIN_DISP_M if frames == 5 else FRAME_MIN_DISP_M * (frames - 1) / 4
    origin = hist[:, -1]
    span = hist[:, -1] - hist[:, max(0, hist.shape[1] - frames)]
    whole = hist[:, -1] - hist[:, 0]
    n_span = span.norm(dim=-1, keepdim=True)
    n_whole = whole.norm(dim=-1, keepdim=True)
    head_vec = torch.stack([torch.cos(heading), torch.sin(heading)], -1).to(hist.dtype)
    head_ok = torch.isfinite(heading)[:, None]
    fallback = torch.where(head_ok, torch.nan_to_num(head_vec),
                           torch.where(n_whole > 1e-3, whole / n_whole.clamp_min(1e-9),
                                       torch.tensor([1.0, 0.0], dtype=hist.dtype, device=hist.device)))
    u = torch.where(n_span > min_disp, span / n_span.clamp_min(1e-9), fallback)
    return origin, u


def to_local(xy: torch.Tensor, origin: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
    """World (anchor-relative) points (B, ..., 2) into the target frame (x ahead, y left)."""
    shape = (xy.shape[0],) + (1,) * (xy.dim() - 2)
    d = xy - origin.view(*shape, 2)
    c, s = u[:, 0].view(shape), u[:, 1].view(shape)
    return torch.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1]], dim=-1)


def to_world(xy: torch.Tensor, origin: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
    shape = (xy.shape[0],) + (1,) * (xy.dim() - 2)
    c, s = u[:, 0].view(shape), u[:, 1].view(shape)
    x = c * xy[..., 0] - s * xy[..., 1]
    y = s * xy[..., 0] + c * xy[..., 1]
    return torch.stack([x, y], dim=-1) + origin.view(*shape, 2)


class ActorNet(nn.Module):
    """1-D convolutions with a feature pyramid over (displacement x, y, valid) per frame."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        chans = list(cfg.actor_blocks)
        self.groups = nn.ModuleList()
        n_in = 3
        for i, c in enumerate(chans):
            stride = 1 if i == 0 else 2
            self.groups.append(nn.Sequential(Res1d(n_in, c, stride=stride), Res1d(c, c)))
            n_in = c
        w = cfg.width
        self.lateral = nn.ModuleList([nn.Sequential(nn.Conv1d(c, w, 3, padding=1, bias=False), nn.GroupNorm(1, w))
                                      for c in chans])
        self.output = Res1d(w, w)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x (N, 3, T) -> (N, width), the feature at the last time step."""
        outs = []
        for g in self.groups:
            x = g(x)
            outs.append(x)
        out = self.lateral[-1](outs[-1])
        for i in range(len(outs) - 2, -1, -1):
            out = nn.functional.interpolate(out, size=outs[i].shape[-1], mode="linear", align_corners=False)
            out = out + self.lateral[i](outs[i])
        return self.output(out)[:, :, -1]


class MapNet(nn.Module):
    """Lane node features from segment centre, vector and attributes, then graph convolution."""

    def __init__(self, cfg: ModelConfig, relations: list[str]):
        super().__init__()
        w = cfg.width
        self.ctr_in = nn.Sequential(nn.Linear(2, w), nn.ReLU(inplace=True), Linear(w, w, act=False))
        self.vec_in = nn.Sequential(nn.Linear(2, w), nn.ReLU(inplace=True), Linear(w, w, act=False))
        self.attr_in = nn.Linear(4, w, bias=False)
        self.fuse = GraphFuse(w, relations, cfg.map_layers)

    def forward(self, ctrs: torch.Tensor, vecs: torch.Tensor, attr: torch.Tensor,
                edges: dict[str, torch.Tensor]) -> torch.Tensor:
        feat = torch.relu(self.ctr_in(ctrs) + self.vec_in(vecs) + self.attr_in(attr))
        return self.fuse(feat, edges)


class AttStack(nn.Module):
    def __init__(self, n_agt: int, n_ctx: int, layers: int):
        super().__init__()
        self.att = nn.ModuleList([Att(n_agt, n_ctx) for _ in range(layers)])

    def forward(self, agts, agt_ctrs, ctx, ctx_ctrs, hi, wi):
        for a in self.att:
            agts = a(agts, agt_ctrs, ctx, ctx_ctrs, hi, wi)
        return agts


class PredHead(nn.Module):
    """K regression heads and LaneGCN's destination-aware scoring (AttDest + classifier)."""

    def __init__(self, width: int, num_modes: int, t_fut: int, cumulative: bool = True):
        super().__init__()
        self.num_modes, self.t_fut, self.cumulative = num_modes, t_fut, cumulative
        self.reg = nn.ModuleList([nn.Sequential(LinearRes(width, width), nn.Linear(width, 2 * t_fut))
                                  for _ in range(num_modes)])
        self.dest_dist = nn.Sequential(nn.Linear(2, width), nn.ReLU(inplace=True), Linear(width, width))
        self.dest_agt = Linear(2 * width, width)
        self.cls = nn.Sequential(LinearRes(width, width), nn.Linear(width, 1))

    def forward(self, feat: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """feat (B, C) -> local trajectories (B, K, Tf, 2) and scores (B, K)."""
        b = feat.shape[0]
        steps = torch.stack([h(feat) for h in self.reg], dim=1).view(b, self.num_modes, self.t_fut, 2)
        # per-step displacements summed into positions (ours): LaneGCN regresses positions directly;
        # the cumulative form reaches 30-50 m horizons in far fewer epochs on a CPU budget
        reg = torch.cumsum(steps, dim=2) if self.cumulative else steps
        dest = reg[:, :, -1].detach()  # LaneGCN scores modes by their end point, without moving it
        d = self.dest_dist(-dest.reshape(-1, 2))  # agent at the local origin
        f = self.dest_agt(torch.cat([d, feat.repeat_interleave(self.num_modes, 0)], dim=1))
        scores = self.cls(f).view(b, self.num_modes)
        return reg, scores


@register_model
class LaneGCN(Model):
    """The default predictor (``--model lanegcn``)."""

    name = "lanegcn"
    label = "LaneGCN"
    code_version = MODEL_CODE_VERSION
    uses_map = True

    def __init__(self, cfg: ModelConfig, t_hist: int, t_fut: int):
        super().__init__()
        self.cfg, self.t_hist, self.t_fut = cfg, t_hist, t_fut
        # the frame's heading rule (frame_from_history): ModelConfig.frame_frames, part of the model key
        self.frame_frames = int(cfg.frame_frames)
        self.feature_dim = cfg.width  # SSAT's head sits on the target's feature after A2A
        self.relations = [f"pre{k}" for k in range(cfg.num_scales)] + \
            [f"suc{k}" for k in range(cfg.num_scales)] + ["left", "right"]
        w = cfg.width
        self.actor_net = ActorNet(cfg)
        # ModelConfig.kinematics_input: the scale ActorNet's normalisation hides, given back
        self.kin_net = (nn.Sequential(nn.Linear(4, w), nn.ReLU(inplace=True), nn.Linear(w, w))
                        if cfg.kinematics_input else None)
        self.map_net = MapNet(cfg, self.relations)
        self.a2m = AttStack(w, w, cfg.fusion_layers)
        self.m2m = GraphFuse(w, self.relations, cfg.map_layers)
        self.m2a = AttStack(w, w, cfg.fusion_layers)
        self.a2a = AttStack(w, w, cfg.fusion_layers)
        self.head = PredHead(w, cfg.num_modes, t_fut, cfg.cumulative_output)

    # -- feature extractor F (SSAT's terminology) ----------------------------------------------
    def features(self, batch: Batch, hist: torch.Tensor | None = None,
                 frame: tuple[torch.Tensor, torch.Tensor] | None = None) -> tuple[torch.Tensor, tuple]:
        """Per-target feature after actor-actor fusion (B, width) and the frame (origin, u).

        ``frame``: use this (origin, u) instead of the frame of ``hist`` (a study of the frame's
        part in an attack, ``scripts/frame_study.py``); None, the default: the frame of ``hist``."""
        hist = batch.hist if hist is None else hist
        b, th = hist.shape[:2]
        origin, u = frame_from_history(hist, batch.heading, self.frame_frames) if frame is None else frame
        # actors: target first, then neighbours, all in the target's frame
        pos = torch.cat([hist[:, None], batch.nbr_hist.to(hist.dtype)], dim=1)  # (B, A, Th, 2)
        valid = torch.cat([torch.ones(b, 1, th, dtype=torch.bool, device=hist.device), batch.nbr_valid], dim=1)  # (B, A, Th)
        local = to_local(pos, origin, u) * valid[..., None]
        disp = torch.zeros_like(local)
        step_ok = valid[:, :, 1:] & valid[:, :, :-1]
        disp[:, :, 1:] = (local[:, :, 1:] - local[:, :, :-1]) * step_ok[..., None]
        a = pos.shape[1]
        x = torch.cat([disp, valid[..., None].to(hist.dtype)], dim=-1)  # (B, A, Th, 3)
        actor_mask = valid.any(dim=-1)  # (B, A)
        # last valid position of each actor as its centre for the fusion distances
        t_idx = torch.arange(th, device=hist.device).expand_as(valid)
        last = torch.where(valid, t_idx, torch.full_like(t_idx, -1)).max(dim=-1).values.clamp_min(0)
        ctrs = torch.gather(local, 2, last[..., None, None].expand(b, a, 1, 2)).squeeze(2)  # (B, A, 2)
        flat_mask = actor_mask.reshape(-1)
        feats = x.new_zeros(b * a, self.cfg.width)
        idx = flat_mask.nonzero(as_tuple=True)[0]
        actor_feats = self.actor_net(x.reshape(b * a, th, 3)[idx].transpose(1, 2))
        if self.kin_net is not None:
            steps = step_ok.sum(dim=-1, keepdim=True).clamp_min(1).to(hist.dtype)  # (B, A, 1)
            kin = torch.cat([disp[:, :, -1], disp.sum(dim=2) / steps], dim=-1)  # last, mean (B, A, 4)
            actor_feats = actor_feats + self.kin_net(kin.reshape(b * a, 4)[idx])
        feats = feats.index_copy(0, idx, actor_feats)
        flat_ctrs = ctrs.reshape(b * a, 2)
        if batch.num_lanes and bool(batch.lane_mask.any()):
            L = batch.num_lanes
            # run the lane graph on real nodes only: padding can be most of a padded batch
            flat_lane_mask = batch.lane_mask.reshape(-1)
            vidx = flat_lane_mask.nonzero(as_tuple=True)[0]
            remap = torch.full((b * L,), -1, dtype=torch.long, device=hist.device)
            remap[vidx] = torch.arange(vidx.numel(), device=hist.device)
            lane_ctrs = to_local(batch.lane_ctrs.to(hist.dtype), origin, u)  # (B, L, 2), for the radius search
            c, s = u[:, 0, None], u[:, 1, None]
            lv = batch.lane_vecs.to(hist.dtype)
            lane_vecs = torch.stack([c * lv[..., 0] + s * lv[..., 1], -s * lv[..., 0] + c * lv[..., 1]], -1)
            node_ctrs = lane_ctrs.reshape(b * L, 2)[vidx]
            edges = {r: remap[e] for r, e in batch.edges.items() if r in self.relations}
            lanes = self.map_net(node_ctrs, lane_vecs.reshape(b * L, 2)[vidx],
                                 batch.lane_attr.to(hist.dtype).reshape(b * L, 4)[vidx], edges)
            hi, wi = pairs_within(lane_ctrs, batch.lane_mask, ctrs, actor_mask, self.cfg.a2m_dist_m)
            lanes = self.a2m(lanes, node_ctrs, feats, flat_ctrs, remap[hi], wi)
            lanes = self.m2m(lanes, edges)
            hi, wi = pairs_within(ctrs, actor_mask, lane_ctrs, batch.lane_mask, self.cfg.m2a_dist_m)
            feats = self.m2a(feats, flat_ctrs, lanes, node_ctrs, hi, remap[wi])
        # A2A for the target alone: every layer attends to the same context (the actors after M2A),
        # so an actor's output depends only on its own row, and only the target's is used. Its pairs
        # are the rows of the all-actor pairs whose query is the target, in the same order, so the
        # result is the all-actor one's target row (ApolloScape, 15 actors on average: forward + backward
        # 1.8-2.4x faster, scripts/bench_model_pass.py)
        hi, wi = pairs_within(ctrs[:, :1], actor_mask[:, :1], ctrs, actor_mask, self.cfg.a2a_dist_m)
        target = feats.view(b, a, -1)[:, 0]
        return self.a2a(target, ctrs[:, 0], feats, flat_ctrs, hi, wi), (origin, u)

    def decode(self, feat: torch.Tensor, frame: tuple) -> Prediction:
        reg, scores = self.head(feat)
        origin, u = frame
        return Prediction(traj=to_world(reg, origin, u), scores=scores)

    def forward(self, batch: Batch, hist: torch.Tensor | None = None) -> Prediction:
        feat, frame = self.features(batch, hist)
        return self.decode(feat, frame)


def num_parameters(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())


def init_seed_everything(seed: int) -> None:
    import random

    import numpy as np

    random.seed(seed)
    np.random.seed(seed % (2**32))
    torch.manual_seed(seed)


__all__ = ["LaneGCN", "frame_from_history", "to_local", "to_world", "num_parameters", "MODEL_CODE_VERSION"]
