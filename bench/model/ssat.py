"""SSAT's semi-supervised adversarial autoencoder on top of the LaneGCN feature extractor
(the SSAT paper, Sec. 3.1 and Fig. 3; docs/METHOD.md §5).

F: LaneGCN up to the target's feature after actor-actor fusion. G: an MLP encoder to the latent
z = [z_lon (1, positive: time headway, LogNormal prior), z_lat (3-class probabilities: forward,
left, right; categorical prior), z_gauss (d, N(0, I) prior)]. R: a decoder from z to the K modes
and their scores. One small MLP discriminator per latent part.

Losses (Eq. 2-5 of the paper):
- ``discriminator_loss``: Eq. 4 maximised = BCE with prior samples as real (1) and detached
  encoder outputs as fake (0), over the discriminators' parameters only.
- ``generator_loss``: Eq. 3 in its non-saturating form, mean over the m=3 parts of
  -log D_i(G(x)), over F and G.
- ``semi_supervised_loss``: Eq. 5, cross-entropy of z_lat against the lateral label plus squared
  error of z_lon against the headway label, each term masked by its own label's presence and
  optionally weighted per sample (the flip re-weighting of Algorithm 1).
- the trajectory loss (Eq. 2 + LaneGCN's score loss) is ``trajrobust.model.loss.trajectory_loss``.
"""

from __future__ import annotations

import torch
from torch import nn

from trajrobust.api import Prediction
from trajrobust.batch import Batch
from trajrobust.model.lanegcn import LaneGCN, PredHead, to_world
from trajrobust.model.layers import Linear
from trajrobust.presets import ModelConfig

# The paper's fit of time headway on Argoverse 1 (Eq. 1): LogNormal(mu, sigma).
LOGNORMAL_MU, LOGNORMAL_SIGMA = 0.0682, 0.647
NUM_LAT_CLASSES = 3


class Priors(nn.Module):
    """Target distributions of the three latent parts, kept as buffers so they travel with the
    weights: LogNormal(mu, sigma) for z_lon, Categorical(probs) one-hot samples for z_lat,
    N(0, I) for z_gauss."""

    def __init__(self, gauss_dim: int, lon_mu: float = LOGNORMAL_MU, lon_sigma: float = LOGNORMAL_SIGMA,
                 lat_probs: tuple[float, float, float] = (1 / 3, 1 / 3, 1 / 3)):
        super().__init__()
        self.gauss_dim = gauss_dim
        self.register_buffer("lon", torch.tensor([lon_mu, lon_sigma], dtype=torch.float))
        self.register_buffer("lat_probs", torch.tensor(lat_probs, dtype=torch.float))

    def set(self, lon_mu: float, lon_sigma: float, lat_probs) -> None:
        self.lon.copy_(torch.tensor([lon_mu, lon_sigma]))
        self.lat_probs.copy_(torch.as_tensor(lat_probs, dtype=torch.float))

    def sample(self, n: int, device: torch.device, generator: torch.Generator | None = None) -> dict[str, torch.Tensor]:
        mu, sigma = float(self.lon[0]), float(self.lon[1])
        lon = torch.exp(mu + sigma * torch.randn(n, 1, generator=generator)).to(device)
        cls = torch.multinomial(self.lat_probs.cpu(), n, replacement=True, generator=generator)
        lat = nn.functional.one_hot(cls, NUM_LAT_CLASSES).float().to(device)
        gauss = torch.randn(n, self.gauss_dim, generator=generator).to(device)
        return {"lon": lon, "lat": lat, "gauss": gauss}


def _mlp(n_in: int, hidden: int, n_out: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(n_in, hidden), nn.LeakyReLU(0.2), nn.Linear(hidden, hidden), nn.LeakyReLU(0.2),
                         nn.Linear(hidden, n_out))


class SSATModel(nn.Module):
    """LaneGCN features -> AAE encoder G -> latent z -> decoder R -> K modes and scores."""

    def __init__(self, cfg: ModelConfig, t_hist: int, t_fut: int, extractor: nn.Module | None = None):
        super().__init__()
        self.cfg = cfg
        # F: any predictor that declares a feature tensor (trajrobust.api.Model.features); only
        # .features() is used, its own head stays unused
        self.extractor = LaneGCN(cfg, t_hist, t_fut) if extractor is None else extractor
        w, h, d = cfg.width, cfg.aae_hidden, cfg.z_gauss_dim
        self.z_dim = 1 + NUM_LAT_CLASSES + d
        self.encoder = nn.Sequential(Linear(int(self.extractor.feature_dim), h), nn.Linear(h, self.z_dim))
        self.decoder_in = nn.Sequential(nn.Linear(self.z_dim, w), nn.ReLU(), Linear(w, w))
        self.decoder = PredHead(w, cfg.num_modes, t_fut, cfg.cumulative_output)
        self.disc = nn.ModuleDict({"lon": _mlp(1, h, 1), "lat": _mlp(NUM_LAT_CLASSES, h, 1), "gauss": _mlp(d, h, 1)})
        self.priors = Priors(gauss_dim=d)

    # parameter sets of the two alternating steps
    def generator_parameters(self) -> list[nn.Parameter]:
        """F and G (the generator step of Eq. 3)."""
        return [*self.extractor.parameters(), *self.encoder.parameters()]

    def main_parameters(self) -> list[nn.Parameter]:
        """F, G and R: everything but the discriminators."""
        return [*self.generator_parameters(), *self.decoder_in.parameters(), *self.decoder.parameters()]

    def discriminator_parameters(self) -> list[nn.Parameter]:
        return list(self.disc.parameters())

    def load_extractor(self, trained: nn.Module) -> None:
        """Start F from a trained predictor (the paper fine-tunes the AAE on a trained extractor)."""
        self.extractor.load_state_dict(trained.state_dict())

    def load_pretrained(self, trained: nn.Module) -> None:
        """F from a trained predictor, and R from its prediction head where it has LaneGCN's (the same
        class and shapes: only the latent layers in between start from scratch) (ours); another
        predictor's decoder R starts from scratch."""
        self.load_extractor(trained)
        head = getattr(trained, "head", None)
        if isinstance(head, PredHead) and all(a.shape == b.shape for a, b in
                                              zip(head.state_dict().values(), self.decoder.state_dict().values())):
            self.decoder.load_state_dict(head.state_dict())

    def new_parameters(self) -> list[nn.Parameter]:
        """The layers a trained LaneGCN has no counterpart of: the encoder G and the decoder's input."""
        return [*self.encoder.parameters(), *self.decoder_in.parameters()]

    def pretrained_parameters(self) -> list[nn.Parameter]:
        """F and R, which :meth:`load_pretrained` starts from a trained LaneGCN."""
        return [*self.extractor.parameters(), *self.decoder.parameters()]

    def encode(self, feat: torch.Tensor) -> dict[str, torch.Tensor]:
        raw = self.encoder(feat)
        # z_lon = exp(.) keeps it positive, as the log-normal prior's support
        lon = torch.exp(raw[:, :1].clamp(-6, 4))
        lat_logits = raw[:, 1:1 + NUM_LAT_CLASSES]
        return {"lon": lon, "lat_logits": lat_logits, "lat": torch.softmax(lat_logits, dim=-1),
                "gauss": raw[:, 1 + NUM_LAT_CLASSES:]}

    def forward(self, batch: Batch, hist: torch.Tensor | None = None) -> Prediction:
        feat, (origin, u) = self.extractor.features(batch, hist)
        z = self.encode(feat)
        zcat = torch.cat([z["lon"], z["lat"], z["gauss"]], dim=-1)
        reg, scores = self.decoder(self.decoder_in(zcat))
        return Prediction(traj=to_world(reg, origin, u), scores=scores,
                          extras={"z_lon": z["lon"][:, 0], "z_lat_logits": z["lat_logits"], "z_lat": z["lat"],
                                  "z_gauss": z["gauss"]})


def _latents(pred: Prediction) -> dict[str, torch.Tensor]:
    e = pred.extras
    return {"lon": e["z_lon"][:, None], "lat": e["z_lat"], "gauss": e["z_gauss"]}


def discriminator_loss(model: SSATModel, pred: Prediction, generator: torch.Generator | None = None
                       ) -> tuple[torch.Tensor, dict[str, float]]:
    """Eq. 4 as a minimisation: BCE(D(prior), 1) + BCE(D(G(x).detach()), 0), summed over parts.

    Returns the loss and each discriminator's accuracy (real and fake together)."""
    z = {k: v.detach() for k, v in _latents(pred).items()}
    n = z["lon"].shape[0]
    prior = model.priors.sample(n, z["lon"].device, generator)
    bce = nn.functional.binary_cross_entropy_with_logits
    total = z["lon"].new_zeros(())
    acc = {}
    for part in ("lon", "lat", "gauss"):
        real, fake = model.disc[part](prior[part]), model.disc[part](z[part])
        total = total + bce(real, torch.ones_like(real)) + bce(fake, torch.zeros_like(fake))
        acc[part] = float(((real > 0).float().mean() + (fake < 0).float().mean()) / 2)
    return total, acc


def generator_loss(model: SSATModel, pred: Prediction) -> torch.Tensor:
    """Eq. 3, non-saturating: (1/m) sum_i -log D_i(G(x)) (gradients reach F and G)."""
    z = _latents(pred)
    bce = nn.functional.binary_cross_entropy_with_logits
    losses = []
    for part in ("lon", "lat", "gauss"):
        logit = model.disc[part](z[part])
        losses.append(bce(logit, torch.ones_like(logit)))
    return torch.stack(losses).mean()


def semi_supervised_loss(pred: Prediction, lat_label: torch.Tensor, headway: torch.Tensor,
                         weights: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
    """Eq. 5: CE(z_lat, lateral label) + (headway - z_lon)^2, each masked by its own label.

    ``weights`` (B,) multiplies each sample's terms (Algorithm 1's higher weight where the
    attacked lateral class is wrong). Means are over the labelled samples of each term.
    """
    logits, z_lon = pred.extras["z_lat_logits"], pred.extras["z_lon"]
    w = torch.ones_like(z_lon) if weights is None else weights.to(z_lon.dtype)
    lat_mask = (lat_label >= 0).to(z_lon.dtype)
    lon_mask = torch.isfinite(headway).to(z_lon.dtype)
    ce = nn.functional.cross_entropy(logits, lat_label.clamp_min(0), reduction="none")
    se = (torch.nan_to_num(headway) - z_lon) ** 2
    lat_term = (ce * lat_mask * w).sum() / lat_mask.sum().clamp_min(1.0)
    lon_term = (se * lon_mask * w).sum() / lon_mask.sum().clamp_min(1.0)
    return {"semi_lat": lat_term, "semi_lon": lon_term, "semi": lat_term + lon_term}
