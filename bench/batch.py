"""Batching scenarios of different sizes into padded tensors (docs/SCENARIO.md, "Batch").

Positions in a batch are **anchor-relative world coordinates**: the world frame shifted by a
per-scenario anchor (the benign last observed position, kept in float64 in ``anchor``), so float32
keeps centimetres even for city coordinates in the thousands. A shift is not a rotation:
perturbations, distances and directions are exactly those of the world frame, and adding
``anchor`` back gives the dataset's own coordinates.
"""

from __future__ import annotations

from dataclasses import dataclass, fields, replace
from typing import Sequence

import numpy as np
import torch

from trajrobust.datasets.scenario import Scenario

EDGE_PREFIXES = ("pre", "suc")


@dataclass
class Batch:
    scenario_id: list[str]
    hist: torch.Tensor  # (B, Th, 2) target history
    fut: torch.Tensor  # (B, Tf, 2) target future (0 where has_fut is False)
    has_fut: torch.Tensor  # (B,) bool
    anchor: torch.Tensor  # (B, 2) float64, add to get world coordinates
    heading: torch.Tensor  # (B,) dataset heading at the last observed frame, NaN = unknown
    dt: torch.Tensor  # (B,)
    nbr_hist: torch.Tensor  # (B, N, Th, 2)
    nbr_valid: torch.Tensor  # (B, N, Th) bool
    lane_ctrs: torch.Tensor  # (B, L, 2)
    lane_vecs: torch.Tensor  # (B, L, 2)
    lane_attr: torch.Tensor  # (B, L, 4): turn left, turn right, control, intersection
    lane_mask: torch.Tensor  # (B, L) bool
    edges: dict[str, torch.Tensor]  # relation -> (2, E) flat indices into B*L (u, v)
    lat_label: torch.Tensor  # (B,) long, -1 = none
    headway: torch.Tensor  # (B,) float, NaN = none

    @property
    def size(self) -> int:
        return int(self.hist.shape[0])

    @property
    def num_lanes(self) -> int:
        return int(self.lane_ctrs.shape[1])

    def to(self, device: torch.device | str) -> "Batch":
        kw = {}
        for f in fields(self):
            v = getattr(self, f.name)
            if isinstance(v, torch.Tensor):
                kw[f.name] = v.to(device)
            elif isinstance(v, dict):
                kw[f.name] = {k: t.to(device) for k, t in v.items()}
        return replace(self, **kw)

    def repeat(self, r: int) -> "Batch":
        """Each scenario r times in a row: [s0, s0, ..., s1, s1, ...] (for attack restarts)."""
        return self.select(torch.arange(self.size, device=self.hist.device).repeat_interleave(r))

    def select(self, idx: torch.Tensor | Sequence[int]) -> "Batch":
        """A batch of the scenarios at ``idx`` (repeats allowed), edges re-indexed."""
        idx = torch.as_tensor(idx, dtype=torch.long, device=self.hist.device)
        L = self.num_lanes
        kw = {}
        for f in fields(self):
            v = getattr(self, f.name)
            if f.name == "scenario_id":
                kw[f.name] = [v[i] for i in idx.tolist()]
            elif isinstance(v, torch.Tensor):
                kw[f.name] = v[idx]
        new_edges = {}
        if L:
            for rel, e in self.edges.items():
                owner = e[0] // L  # scenario of each edge
                # for every selected position p, the edges of scenario idx[p], shifted to block p
                counts = torch.bincount(owner, minlength=self.size)
                starts = torch.cumsum(counts, 0) - counts
                order = torch.argsort(owner, stable=True)
                e_sorted = e[:, order]
                sel_counts = counts[idx]
                total = int(sel_counts.sum())
                if total == 0:
                    new_edges[rel] = e.new_zeros((2, 0))
                    continue
                pos = torch.repeat_interleave(torch.arange(len(idx), device=e.device), sel_counts)
                within = torch.arange(total, device=e.device) - torch.repeat_interleave(
                    torch.cumsum(sel_counts, 0) - sel_counts, sel_counts)
                src = starts[idx][pos] + within
                picked = e_sorted[:, src]
                new_edges[rel] = picked % L + (pos * L)[None, :]
        else:
            new_edges = {rel: e.clone() for rel, e in self.edges.items()}
        kw["edges"] = new_edges
        return replace(self, **kw)


def collate(scenarios: Sequence[Scenario], num_scales: int | None = None) -> Batch:
    """Pad scenarios to one batch. ``num_scales`` fixes the number of pre/suc dilations."""
    b = len(scenarios)
    if b == 0:
        raise ValueError("collate needs at least one scenario")
    th = scenarios[0].t_hist
    n_max = max(s.nbr_hist_xy_m.shape[0] for s in scenarios)
    l_max = max((s.lanes.num_nodes if s.lanes is not None else 0) for s in scenarios)
    if num_scales is None:
        num_scales = max((s.lanes.num_scales for s in scenarios if s.lanes is not None), default=0)
    anchor = np.stack([s.hist_xy_m[-1] for s in scenarios]).astype(np.float64)
    hist = np.stack([s.hist_xy_m for s in scenarios]) - anchor[:, None]
    fut_raw = np.stack([s.fut_xy_m for s in scenarios]) - anchor[:, None]
    has_fut = np.isfinite(fut_raw).all(axis=(1, 2))
    fut = np.where(np.isfinite(fut_raw), fut_raw, 0.0)
    nbr = np.zeros((b, n_max, th, 2))
    nbr_valid = np.zeros((b, n_max, th), bool)
    ctrs = np.zeros((b, l_max, 2))
    vecs = np.zeros((b, l_max, 2))
    attr = np.zeros((b, l_max, 4))
    lmask = np.zeros((b, l_max), bool)
    rels = [f"pre{k}" for k in range(num_scales)] + [f"suc{k}" for k in range(num_scales)] + ["left", "right"]
    edges: dict[str, list[np.ndarray]] = {r: [] for r in rels}
    for i, s in enumerate(scenarios):
        n = s.nbr_hist_xy_m.shape[0]
        if n:
            nbr[i, :n] = np.where(s.nbr_valid[..., None], s.nbr_hist_xy_m - anchor[i], 0.0)
            nbr_valid[i, :n] = s.nbr_valid
        g = s.lanes
        if g is not None and g.num_nodes:
            L = g.num_nodes
            ctrs[i, :L] = g.ctrs_m - anchor[i]
            vecs[i, :L] = g.vecs_m
            attr[i, :L, :2] = g.turn
            attr[i, :L, 2] = g.control
            attr[i, :L, 3] = g.intersect
            lmask[i, :L] = True
            for k in range(num_scales):
                for prefix, lst in (("pre", g.pre), ("suc", g.suc)):
                    # scales beyond what the scenario has reuse its coarsest one
                    if lst:
                        edges[f"{prefix}{k}"].append(lst[min(k, len(lst) - 1)] + i * l_max)
            edges["left"].append(g.left + i * l_max)
            edges["right"].append(g.right + i * l_max)
    f32 = lambda a: torch.as_tensor(a, dtype=torch.float32)  # noqa: E731
    return Batch(
        scenario_id=[s.scenario_id for s in scenarios],
        hist=f32(hist), fut=f32(fut), has_fut=torch.as_tensor(has_fut),
        anchor=torch.as_tensor(anchor, dtype=torch.float64),
        heading=f32([s.heading_rad for s in scenarios]), dt=f32([s.dt_s for s in scenarios]),
        nbr_hist=f32(nbr), nbr_valid=torch.as_tensor(nbr_valid),
        lane_ctrs=f32(ctrs), lane_vecs=f32(vecs), lane_attr=f32(attr), lane_mask=torch.as_tensor(lmask),
        edges={r: torch.as_tensor(np.concatenate(v, axis=1) if v else np.zeros((2, 0)), dtype=torch.long)
               for r, v in edges.items()},
        lat_label=torch.as_tensor([s.lat_label for s in scenarios], dtype=torch.long),
        headway=f32([s.headway_s for s in scenarios]),
    )
