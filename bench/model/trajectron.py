"""A Trajectron++-style predictor (Salzmann et al., ECCV 2020), ``--model trajectron``.

Written from the paper and the published configuration (``int_ee_me``: history, edge and future
encoders of 32, decoder GRU of 128, p(z|x) MLP of 32, one discrete latent of 25 values, one
Gaussian per latent value, a unicycle for vehicles with acceleration in [-5, 4] m/s^2 and heading
rate in [-0.7, 0.7] rad/s, log-likelihood per step capped at 6, KL floor 0.07); those sizes are
used at every preset. In the target's frame (origin: last observed position, x along the last
observed displacement; the same differentiable frame as LaneGCN's):

- **node history encoder**: LSTM over the target's state per frame (position, velocity,
  acceleration, heading as cos/sin, heading rate);
- **edge encoder**: neighbours' states relative to the target, **summed** over the neighbours
  within 30 m (Trajectron++'s edge-state combination), joined to the target's state, through an
  LSTM; with one edge type (vehicle-vehicle) the attention over edge types is the identity;
- **map encoding** (ours, in place of the raster CNN, whose input the datasets do not have): the
  lane segments within 30 m as points (centre, direction, attributes), an MLP each, max-pooled;
- **CVAE**: context x = [history, edges, map] (SSAT's head sits on it: ``features``); p(z|x) and,
  in training, q(z|x, y) with a bidirectional LSTM over the future; trained on the exact ELBO
  (the expectation over all 25 values of q instead of Trajectron++'s Gumbel samples, ours);
- **decoder**: a GRU per latent value emitting a Gaussian over the controls (acceleration, heading
  rate) each step, integrated through the unicycle into positions, the covariance propagated with
  the dynamics' Jacobians, so the likelihood is of the positions.

Outputs: the "most likely" prediction (the most probable z, the mean controls) as the top mode and
the K-1 next most probable z values as the other modes (K = ``ModelConfig.num_modes``; ours: the
most probable values rather than random samples, so that the K = 6 modes repeat), scores log p(z|x).
The attack differentiates the whole forward pass, the dynamics integration included.
"""

from __future__ import annotations

import torch
from torch import nn

from trajrobust.api import Model, Prediction, register_model
from trajrobust.batch import Batch
from trajrobust.model.lanegcn import frame_from_history, to_local, to_world
from trajrobust.presets import ModelConfig

HIST_DIM, EDGE_DIM, FUT_DIM, DEC_DIM, PZX_DIM, MAP_DIM = 32, 32, 32, 128, 32, 32  # the published sizes
LATENT = 25
MAX_ACC, MIN_ACC, MAX_YAW_RATE = 4.0, -5.0, 0.7  # Trajectron++'s unicycle limits for vehicles
LOG_P_STEP_MAX = 6.0
KL_MIN = 0.07
RADIUS_M = 30.0  # neighbours and lane segments considered
MIN_STD = 0.01
STATE_SCALE = torch.tensor([10.0, 10.0, 10.0, 10.0, 5.0, 5.0, 1.0, 1.0, 1.0])  # keeps LSTM inputs near unit range


def kinematic_states(xy: torch.Tensor, dt: torch.Tensor, valid: torch.Tensor | None = None) -> torch.Tensor:
    """(..., T, 2) positions -> (..., T, 9) states: position, velocity, acceleration, heading (cos, sin)
    and heading rate, by backward differences (the first frame repeats the second's). With ``valid``
    (..., T) a difference is taken only between two valid frames (else 0), so a partial track's
    padding never reads as motion."""
    dt = dt.view(-1, *([1] * (xy.dim() - 1)))
    ok = torch.ones(xy.shape[:-1], dtype=torch.bool, device=xy.device) if valid is None else valid
    step_ok = torch.cat([ok[..., 1:2] & ok[..., :1], ok[..., 1:] & ok[..., :-1]], dim=-1)[..., None]
    vel = torch.diff(xy, dim=-2, prepend=xy[..., :1, :]) / dt
    vel = torch.cat([vel[..., 1:2, :], vel[..., 1:, :]], dim=-2) * step_ok
    acc_ok = torch.cat([step_ok[..., :1, :], step_ok[..., 1:, :] & step_ok[..., :-1, :]], dim=-2)
    acc = torch.diff(vel, dim=-2, prepend=vel[..., :1, :]) / dt * acc_ok
    speed = vel.norm(dim=-1, keepdim=True)
    head = torch.where(speed > 0.5, vel / speed.clamp_min(1e-6), torch.zeros_like(vel))
    ang = torch.atan2(head[..., 1], head[..., 0])
    rate = torch.diff(ang, dim=-1, prepend=ang[..., :1])
    rate = torch.atan2(torch.sin(rate), torch.cos(rate))[..., None] / dt * acc_ok
    return torch.cat([xy * ok[..., None], vel, acc, head, rate], dim=-1)


class Trajectron(Model):
    """Trajectron++-style CVAE with unicycle dynamics (``--model trajectron``)."""

    name = "trajectron"
    label = "Trajectron++"
    code_version = "trajectron-1"
    uses_map = True

    def __init__(self, cfg: ModelConfig, t_hist: int, t_fut: int):
        super().__init__()
        self.cfg, self.t_hist, self.t_fut, self.num_modes = cfg, t_hist, t_fut, int(cfg.num_modes)
        if not 1 <= self.num_modes <= LATENT:
            raise ValueError(f"trajectron: num_modes {self.num_modes} must be between 1 and {LATENT}")
        self.register_buffer("state_scale", STATE_SCALE.clone(), persistent=False)
        self.hist_enc = nn.LSTM(9, HIST_DIM, batch_first=True)
        self.edge_enc = nn.LSTM(9 + 6, EDGE_DIM, batch_first=True)
        self.map_point = nn.Sequential(nn.Linear(8, MAP_DIM), nn.ReLU(), nn.Linear(MAP_DIM, MAP_DIM))
        self.feature_dim = HIST_DIM + EDGE_DIM + MAP_DIM
        x_dim = self.feature_dim
        self.p_z_x = nn.Sequential(nn.Linear(x_dim, PZX_DIM), nn.ReLU(), nn.Linear(PZX_DIM, LATENT))
        self.fut_enc = nn.LSTM(4, FUT_DIM, batch_first=True, bidirectional=True)
        self.q_z_xy = nn.Linear(x_dim + 2 * FUT_DIM, LATENT)
        self.dec_init = nn.Linear(x_dim + LATENT, DEC_DIM)
        self.dec_cell = nn.GRUCell(x_dim + LATENT + 2, DEC_DIM)
        self.dec_out = nn.Linear(DEC_DIM, 5)  # control mean (2), log std (2), correlation (1)

    # -- encoder --------------------------------------------------------------------------------
    def features(self, batch: Batch, hist: torch.Tensor | None = None) -> tuple[torch.Tensor, tuple]:
        """The context x (B, 96) and the frame (origin, u)."""
        hist = batch.hist if hist is None else hist
        origin, u = frame_from_history(hist, batch.heading)
        dt = batch.dt.to(hist.dtype)
        local = to_local(hist, origin, u)
        state = kinematic_states(local, dt)  # (B, Th, 9)
        _, (h_hist, _) = self.hist_enc(state / self.state_scale)
        nbr = to_local(batch.nbr_hist.to(hist.dtype), origin, u)  # (B, N, Th, 2)
        if nbr.shape[1]:
            nstate = kinematic_states(nbr.flatten(0, 1), dt.repeat_interleave(nbr.shape[1]),
                                      batch.nbr_valid.flatten(0, 1)).view(*nbr.shape[:3], 9)
            rel = nstate[..., :6] - state[:, None, :, :6]
            near = batch.nbr_valid & (rel[..., :2].norm(dim=-1) <= RADIUS_M)
            summed = (rel * near[..., None]).sum(dim=1)  # (B, Th, 6): Trajectron++'s sum over neighbours
        else:
            summed = state.new_zeros(state.shape[0], state.shape[1], 6)
        _, (h_edge, _) = self.edge_enc(torch.cat([state / self.state_scale, summed / self.state_scale[:6]], dim=-1))
        feat = [h_hist[-1], h_edge[-1], self._map(batch, origin, u, hist.dtype)]
        return torch.cat(feat, dim=-1), (origin, u)

    def _map(self, batch: Batch, origin: torch.Tensor, u: torch.Tensor, dtype: torch.dtype) -> torch.Tensor:
        b = origin.shape[0]
        if not batch.num_lanes:
            return origin.new_zeros(b, MAP_DIM)
        ctrs = to_local(batch.lane_ctrs.to(dtype), origin, u)
        c, s = u[:, 0, None], u[:, 1, None]
        lv = batch.lane_vecs.to(dtype)
        vecs = torch.stack([c * lv[..., 0] + s * lv[..., 1], -s * lv[..., 0] + c * lv[..., 1]], -1)
        near = batch.lane_mask & (ctrs.norm(dim=-1) <= RADIUS_M)
        pts = torch.cat([ctrs / 10.0, vecs / 4.0, batch.lane_attr.to(dtype)], dim=-1)
        f = self.map_point(pts).masked_fill(~near[..., None], float("-inf")).max(dim=1).values
        return torch.where(torch.isfinite(f), f, torch.zeros_like(f))

    # -- decoder --------------------------------------------------------------------------------
    def _decode(self, x: torch.Tensor, z: torch.Tensor, v0: torch.Tensor, phi0: torch.Tensor,
                dt: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """x (R, C), one-hot z (R, 25), initial speed and heading (R,) -> local position means
        (R, Tf, 2) and covariances (R, Tf, 2, 2) through the unicycle."""
        r = x.shape[0]
        h = torch.tanh(self.dec_init(torch.cat([x, z], dim=-1)))
        ctrl = x.new_zeros(r, 2)
        px, py, phi, v = x.new_zeros(r), x.new_zeros(r), phi0, v0
        cov = x.new_zeros(r, 4, 4)
        eye = torch.eye(4, dtype=x.dtype, device=x.device)
        means, covs = [], []
        for _ in range(self.t_fut):
            h = self.dec_cell(torch.cat([x, z, ctrl], dim=-1), h)
            out = self.dec_out(h)
            acc = (MAX_ACC + MIN_ACC) / 2 + (MAX_ACC - MIN_ACC) / 2 * torch.tanh(out[:, 0])
            yaw = MAX_YAW_RATE * torch.tanh(out[:, 1])
            std = nn.functional.softplus(out[:, 2:4]) + MIN_STD
            rho = 0.95 * torch.tanh(out[:, 4])
            ctrl = torch.stack([acc, yaw], dim=-1)
            # semi-implicit Euler: heading and speed first, then the position with the new ones
            phi_n, v_n = phi + yaw * dt, (v + acc * dt).clamp_min(0.0)
            cs, sn = torch.cos(phi_n), torch.sin(phi_n)
            px, py = px + v_n * cs * dt, py + v_n * sn * dt
            # state (x, y, phi, v): Jacobians of the step w.r.t. the state (F) and the controls (G)
            zeros, ones = torch.zeros_like(dt), torch.ones_like(dt)
            F = torch.stack([
                torch.stack([ones, zeros, -v_n * sn * dt, cs * dt], -1),
                torch.stack([zeros, ones, v_n * cs * dt, sn * dt], -1),
                torch.stack([zeros, zeros, ones, zeros], -1),
                torch.stack([zeros, zeros, zeros, ones], -1)], dim=1)
            G = torch.stack([
                torch.stack([cs * dt * dt, -v_n * sn * dt * dt], -1),
                torch.stack([sn * dt * dt, v_n * cs * dt * dt], -1),
                torch.stack([zeros, dt], -1),
                torch.stack([dt, zeros], -1)], dim=1)
            s_u = torch.stack([torch.stack([std[:, 0] ** 2, rho * std[:, 0] * std[:, 1]], -1),
                               torch.stack([rho * std[:, 0] * std[:, 1], std[:, 1] ** 2], -1)], dim=1)
            cov = F @ cov @ F.transpose(1, 2) + G @ s_u @ G.transpose(1, 2) + 1e-6 * eye
            phi, v = phi_n, v_n
            means.append(torch.stack([px, py], dim=-1))
            covs.append(cov[:, :2, :2])
        return torch.stack(means, dim=1), torch.stack(covs, dim=1)

    def forward(self, batch: Batch, hist: torch.Tensor | None = None) -> Prediction:
        hist = batch.hist if hist is None else hist
        x, (origin, u) = self.features(batch, hist)
        b = x.shape[0]
        logp = torch.log_softmax(self.p_z_x(x), dim=-1)  # (B, 25)
        # the modes decoded: every latent value in training (the ELBO needs them), else the K most probable
        if self.training:
            zs = torch.arange(LATENT, device=x.device).expand(b, LATENT)
        else:
            zs = logp.topk(self.num_modes, dim=-1).indices  # (B, K), most probable first
        k = zs.shape[1]
        dt = batch.dt.to(x.dtype)
        local = to_local(hist, origin, u)
        last = local[:, -1] - local[:, -2]
        speed = last.norm(dim=-1)
        phi0 = torch.where(speed > 0.05, torch.atan2(last[:, 1], last[:, 0] + 1e-9), torch.zeros_like(speed))
        v0 = speed / dt
        onehot = nn.functional.one_hot(zs, LATENT).to(x.dtype).reshape(b * k, LATENT)
        mu, cov = self._decode(x.repeat_interleave(k, 0), onehot, v0.repeat_interleave(k), phi0.repeat_interleave(k),
                               dt.repeat_interleave(k))
        mu, cov = mu.view(b, k, self.t_fut, 2), cov.view(b, k, self.t_fut, 2, 2)
        scores = torch.gather(logp, 1, zs)
        if self.training:  # the K most probable as the prediction, the rest for the loss
            top = scores.topk(self.num_modes, dim=-1).indices
            traj = torch.gather(mu, 1, top[..., None, None].expand(-1, -1, self.t_fut, 2))
            out_scores = torch.gather(scores, 1, top)
        else:
            traj, out_scores = mu, scores
        return Prediction(traj=to_world(traj, origin, u), scores=out_scores,
                          extras={"context": x, "logp_z": logp, "mu_local": mu, "cov_local": cov,
                                  "origin": origin, "u": u})

    # -- loss -----------------------------------------------------------------------------------
    def loss(self, pred: Prediction, fut: torch.Tensor, has_fut: torch.Tensor | None = None,
             weights: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
        """The negative ELBO per predicted step: -(E_q[log p(y | x, z)] - max(KL(q || p), 0.07)) / Tf,
        the expectation exact over the 25 values (needs a train-mode prediction)."""
        e = pred.extras
        mu, cov = e["mu_local"], e["cov_local"]
        if mu.shape[1] != LATENT:
            raise ValueError("trajectron's loss needs a prediction made in train mode (every latent value decoded)")
        y = to_local(fut.to(mu.dtype), e["origin"], e["u"])  # (B, Tf, 2)
        vel = torch.diff(y, dim=1, prepend=y.new_zeros(y.shape[0], 1, 2))
        _, (h, _) = self.fut_enc(torch.cat([y / 10.0, vel], dim=-1))
        logq = torch.log_softmax(self.q_z_xy(torch.cat([e["context"], h[0], h[1]], dim=-1)), dim=-1)
        q = logq.exp()
        diff = (y[:, None] - mu)[..., None]  # (B, 25, Tf, 2, 1)
        inv = torch.linalg.inv(cov)
        maha = (diff.transpose(-1, -2) @ inv @ diff)[..., 0, 0]
        logdet = torch.logdet(cov)
        ll_step = (-0.5 * (maha + logdet) - torch.log(torch.tensor(2 * torch.pi, dtype=mu.dtype))).clamp_max(LOG_P_STEP_MAX)
        ll = ll_step.sum(dim=-1)  # (B, 25)
        rec = (q * ll).sum(dim=-1)
        kl = (q * (logq - e["logp_z"])).sum(dim=-1)
        per = -(rec - kl.clamp_min(KL_MIN)) / self.t_fut
        w = torch.ones_like(per) if weights is None else weights.to(per.dtype)
        if has_fut is not None:
            w = w * has_fut.to(per.dtype)
        total = (per * w).sum() / w.sum().clamp_min(1e-9)
        return {"total": total, "nll": (-(rec) / self.t_fut * w).sum().detach() / w.sum().clamp_min(1e-9),
                "kl": (kl * w).sum().detach() / w.sum().clamp_min(1e-9)}


register_model(Trajectron)
