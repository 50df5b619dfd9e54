"""Contract test suite for predictor plugins: ``check_model`` raises AssertionError naming the failure.

Every registered model passes it (tests/test_models.py); a plugin author runs it from pytest::

    from trajrobust.model.contract import check_model

    def test_my_model():
        check_model("my-model")          # or the class

What it checks (the contract of :class:`trajrobust.api.Model`), on the attack contract's small
scenarios (:func:`trajrobust.attacks.contract.contract_scenarios`), in float64:

1. the class is well formed: a subclass of ``Model`` with ``name``, ``code_version``, ``uses_map``;
   ``feature_dim`` None or a positive int;
2. outputs: ``traj`` (B, K, Tf, 2) with K = ``num_modes`` and ``scores`` (B, K), finite, in the
   batch's anchor-relative world frame: shifting the whole scene (history, neighbours, lanes) by a
   vector shifts every predicted position by it and leaves the scores alone;
3. ``hist`` is used and differentiable: the prediction depends on it (not on ``batch.hist``), and
   autograd's directional derivative of the top mode matches central finite differences;
4. determinism: two calls in eval mode give the same outputs; the batch is not modified; each
   scenario's output does not depend on the others in its batch (one at a time = together);
5. ``features`` (when ``feature_dim`` is declared) returns (B, feature_dim) and a frame
   (origin (B, 2), unit u (B, 2)); ``loss`` of a train-mode prediction is a finite scalar with
   gradients reaching the parameters;
6. device placement: with ``device`` given (e.g. ``"cuda"``) the outputs live on it.
"""

from __future__ import annotations

from typing import Any

import torch

from trajrobust.api import Model
from trajrobust.attacks.contract import contract_scenarios
from trajrobust.attacks.perf import cast_batch
from trajrobust.batch import Batch, collate
from trajrobust.presets import ModelConfig


def _require(cond: bool, msg: str) -> None:
    if not cond:
        raise AssertionError(msg)


def _shifted(batch: Batch, shift: torch.Tensor) -> Batch:
    """The same scenes moved by ``shift`` (2,) in the batch frame (history, neighbours, lanes, future)."""
    from dataclasses import replace

    valid = batch.nbr_valid[..., None].to(batch.nbr_hist.dtype)
    return replace(batch, hist=batch.hist + shift, fut=batch.fut + shift, nbr_hist=batch.nbr_hist + shift * valid,
                   lane_ctrs=batch.lane_ctrs + shift * batch.lane_mask[..., None].to(batch.lane_ctrs.dtype))


def check_model(model: Any, cfg: ModelConfig | None = None, *, device: str | torch.device = "cpu",
                n: int = 5, seed: int = 0, fd_eps: float = 1e-5, fd_rtol: float = 1e-3) -> str:
    """Run the contract on ``model`` (a registered name, a class or an instance); returns its name."""
    from trajrobust.registry import MODELS

    cls = MODELS.get(model) if isinstance(model, str) else (model if isinstance(model, type) else type(model))
    name = getattr(cls, "name", cls.__name__)
    _require(isinstance(cls, type) and issubclass(cls, Model), f"model {name!r}: must subclass trajrobust.api.Model")
    for attr in ("name", "code_version", "uses_map"):
        _require(hasattr(cls, attr), f"model {name!r}: needs a class attribute {attr!r}")
    scen = contract_scenarios(n, seed)
    t_hist, t_fut = scen[0].t_hist, scen[0].t_fut
    cfg = cfg or ModelConfig(width=32, num_scales=2, actor_blocks=(16, 32), map_layers=1, fusion_layers=1)
    torch.manual_seed(seed)
    net = model if isinstance(model, torch.nn.Module) else cls(cfg, t_hist, t_fut)
    net = net.to(device=device, dtype=torch.float64).eval()
    fd = getattr(net, "feature_dim", None)
    _require(fd is None or (isinstance(fd, int) and fd > 0), f"model {name!r}: feature_dim must be None or a positive int")
    batch = cast_batch(collate(scen, 2), torch.float64).to(device)
    k = int(cfg.num_modes)

    # 2. shapes, finiteness, frame
    ref_hist = batch.hist.clone()
    with torch.no_grad():
        p = net(batch, batch.hist)
    _require(tuple(p.traj.shape) == (n, k, t_fut, 2), f"model {name!r}: traj has shape {tuple(p.traj.shape)}, "
             f"expected (B, K, Tf, 2) = {(n, k, t_fut, 2)}")
    _require(tuple(p.scores.shape) == (n, k), f"model {name!r}: scores have shape {tuple(p.scores.shape)}, expected {(n, k)}")
    _require(bool(torch.isfinite(p.traj).all() and torch.isfinite(p.scores).all()), f"model {name!r}: non-finite outputs")
    _require(torch.equal(batch.hist, ref_hist), f"model {name!r}: forward modified batch.hist")
    _require(p.traj.device.type == torch.device(device).type, f"model {name!r}: outputs on {p.traj.device}, asked for {device}")
    shift = torch.tensor([7.0, -3.0], dtype=torch.float64, device=batch.hist.device)
    moved = _shifted(batch, shift)
    with torch.no_grad():
        pm = net(moved, moved.hist)
    _require(torch.allclose(pm.traj, p.traj + shift, atol=1e-6),
             f"model {name!r}: outputs are not in the batch's world frame (moving the scene by {shift.tolist()} m "
             f"moved the prediction by {(pm.traj - p.traj).mean(dim=(0, 1, 2)).tolist()})")
    _require(torch.allclose(pm.scores, p.scores, atol=1e-6), f"model {name!r}: scores change when the scene moves")

    # 4. determinism and independence of the batch's other scenarios
    with torch.no_grad():
        again = net(batch, batch.hist)
        alone = net(batch.select([2]), batch.hist[2:3])
    _require(torch.equal(again.traj, p.traj) and torch.equal(again.scores, p.scores),
             f"model {name!r}: two eval-mode calls gave different outputs")
    _require(torch.allclose(alone.traj[0], p.traj[2], atol=1e-6), f"model {name!r}: a scenario's prediction depends "
             f"on the other scenarios of its batch")

    # 3. hist is the input, differentiably
    bumped = batch.hist.clone()
    bumped[:, :-1] += 0.3 * torch.randn(bumped[:, :-1].shape, generator=torch.Generator().manual_seed(seed),
                                        dtype=torch.float64).to(bumped.device)
    with torch.no_grad():
        pb = net(batch, bumped)
    _require(not torch.allclose(pb.traj, p.traj), f"model {name!r}: the prediction ignores the `hist` argument "
             f"(it must replace batch.hist)")
    hist = batch.hist.clone().requires_grad_(True)
    direction = torch.randn(hist.shape, generator=torch.Generator().manual_seed(seed + 1), dtype=torch.float64).to(hist.device)
    direction[:, -1] = 0.0  # the last observed frame moves the frame origin: keep it, as attacks see it
    top_idx = p.scores.argmax(dim=1)

    def top_sum(h: torch.Tensor) -> torch.Tensor:
        out = net(batch, h)
        return out.traj[torch.arange(n, device=h.device), top_idx].sum()

    top_sum(hist).backward()
    _require(hist.grad is not None and bool(torch.isfinite(hist.grad).all()) and bool(hist.grad.abs().sum() > 0),
             f"model {name!r}: no finite, non-zero gradient w.r.t. the history")
    analytic = float((hist.grad * direction).sum())
    with torch.no_grad():
        numeric = float((top_sum(batch.hist + fd_eps * direction) - top_sum(batch.hist - fd_eps * direction)) / (2 * fd_eps))
    _require(abs(analytic - numeric) <= fd_rtol * max(1.0, abs(numeric)),
             f"model {name!r}: autograd's directional derivative {analytic:.6g} differs from the finite difference "
             f"{numeric:.6g}")

    # 5. features and loss
    if fd is not None:
        feat, (origin, u) = net.features(batch, batch.hist)
        _require(tuple(feat.shape) == (n, fd), f"model {name!r}: features have shape {tuple(feat.shape)}, expected {(n, fd)}")
        _require(tuple(origin.shape) == (n, 2) and tuple(u.shape) == (n, 2)
                 and torch.allclose(u.norm(dim=-1), torch.ones(n, dtype=u.dtype, device=u.device), atol=1e-6),
                 f"model {name!r}: features' frame must be origin (B, 2) and a unit heading u (B, 2)")
    from trajrobust.model.factory import model_loss

    net.train()
    net.zero_grad()
    loss = model_loss(net, net(batch, batch.hist), batch.fut, batch.has_fut)["total"]
    net.eval()
    _require(loss.dim() == 0 and bool(torch.isfinite(loss)), f"model {name!r}: loss is not a finite scalar ({loss})")
    loss.backward()
    _require(any(q.grad is not None and bool(q.grad.abs().sum() > 0) for q in net.parameters()),
             f"model {name!r}: the loss's gradient reaches no parameter")
    return name


class ModelCheckFailed(RuntimeError):
    """The predictor a run is about to measure fails :func:`runtime_check`: nothing is stored."""


def _check(cond: bool, msg: str) -> None:
    if not cond:
        raise ModelCheckFailed(msg)


def runtime_check(predictor: Any, test_set: Any, *, num_modes: int, num_scales: int,
                  device: str | torch.device = "cpu", n: int = 4) -> None:
    """The contract's cheap checks on the predictor a run is about to measure, before any result is
    stored (``Runner.run``): output shapes (B, K, Tf, 2) and (B, K), finite outputs on the benign and
    on a perturbed history, and a finite, non-zero input gradient. A model that returns NaN under
    attack, ignores its input or broadcasts a one-step future was stored as a finished run."""
    from trajrobust.train import batches

    if hasattr(predictor, "eval"):
        predictor.eval()  # as it is measured (evaluate_benign does the same)
    scen = [s for s in test_set.scenarios if s.has_future][:n]
    if not scen:
        return
    sub = type(test_set)(**{**test_set.__dict__, "scenarios": scen})
    _, batch = next(iter(batches(sub, len(scen), num_scales, device=device)))
    b, tf = len(scen), test_set.t_fut
    name = type(getattr(predictor, "model", predictor)).__name__
    gen = torch.Generator().manual_seed(0)
    push = 0.3 * torch.rand(batch.hist.shape, generator=gen, dtype=torch.float64).to(batch.hist)
    for label, hist in (("benign", batch.hist), ("perturbed", batch.hist + push)):
        x = hist.detach().clone().requires_grad_(True)
        pred = predictor(batch, x)
        _check(tuple(pred.traj.shape) == (b, num_modes, tf, 2),
                 f"predictor {name}: traj has shape {tuple(pred.traj.shape)} on the test split, expected "
                 f"(B, K, Tf, 2) = {(b, num_modes, tf, 2)}")
        _check(tuple(pred.scores.shape) == (b, num_modes),
                 f"predictor {name}: scores have shape {tuple(pred.scores.shape)}, expected {(b, num_modes)}")
        _check(bool(torch.isfinite(pred.traj).all() and torch.isfinite(pred.scores).all()),
                 f"predictor {name}: non-finite outputs on a {label} history of scenario {scen[0].scenario_id!r}")
        grad = (torch.autograd.grad(pred.traj.sum(), x, allow_unused=True)[0]
                if pred.traj.requires_grad else None)  # a detached output has no gradient to take
        _check(grad is not None and bool(torch.isfinite(grad).all()) and bool(grad.abs().sum() > 0),
                 f"predictor {name}: the input gradient on a {label} history is "
                 f"{'missing' if grad is None else 'not finite' if not bool(torch.isfinite(grad).all()) else 'zero'}; "
                 f"a gradient attack cannot measure it (a gradient-masking defense is the audit's case: bench audit)")
