"""The model passes of an attack: the objective averaged over forward passes, the finiteness
check on predictions and gradients, and the gradient-free SPSA estimate (for trajrobust.attacks.pgd)."""

from __future__ import annotations

from contextlib import contextmanager
from typing import Iterator, Sequence

import torch

from trajrobust.api import Attack, Prediction, Predictor
from trajrobust.batch import Batch
from trajrobust.hashing import stable_hash
from trajrobust.metrics import Truth, directions
from trajrobust.presets import AttackBudget


def _evaluate(predictor: Predictor, batch: Batch, x: torch.Tensor, attack: Attack, truth: Truth,
              eot_samples: int = 1) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(objective of the top mode, surrogate, metric (detached)) per row, each averaged over
    ``eot_samples`` forward passes (a deterministic predictor needs one)."""
    own_surrogate = type(attack).surrogate is not Attack.surrogate
    objs, surrs, mets = [], [], []
    for _ in range(int(eot_samples)):
        pred: Prediction = predictor(batch, x)
        require_finite(pred.traj, batch, attack, "prediction")
        require_finite(pred.scores, batch, attack, "mode scores")  # NaN scores pick an arbitrary top mode
        top = pred.top()
        obj = attack.objective(top, truth)
        objs.append(obj)
        surrs.append(attack.surrogate(pred, truth) if own_surrogate else obj)
        with torch.no_grad():
            mets.append(attack.metric(top.detach(), truth).double())
    if eot_samples == 1:
        return objs[0], surrs[0], mets[0]
    return torch.stack(objs).mean(0), torch.stack(surrs).mean(0), torch.stack(mets).mean(0)


class NonFiniteOutput(RuntimeError):
    """The predictor gave a NaN or infinite prediction or input gradient on an attacked history: the
    run cannot be measured (it used to be stored with the attack "failing", attacked = benign)."""


def require_finite(values: torch.Tensor, batch: Batch, attack: Attack, what: str) -> None:
    """Raise :class:`NonFiniteOutput` naming the first scenario whose ``values`` (rows first) are not all finite."""
    ok = torch.isfinite(values.detach()).flatten(1).all(dim=1)
    if not bool(ok.all()):
        k = int((~ok).nonzero()[0])
        ids = getattr(batch, "scenario_id", None)
        name = ids[k] if ids is not None and k < len(ids) else f"row {k}"
        raise NonFiniteOutput(f"attack {attack.name!r}: the predictor's {what} is not finite for scenario {name!r} "
                              f"under a perturbed history; a run that cannot be measured is not stored as a result")


def probe_seeds(seed: int, scenario_ids: Sequence[str], restarts: Sequence[int]) -> list[int]:
    """Per row, the seed of its SPSA probes (keyed like the starts, so batching changes nothing)."""
    return [int(stable_hash({"spsa": int(seed), "scenario": str(s), "restart": int(r)}), 16) & (2**62 - 1)
            for s, r in zip(scenario_ids, restarts)]


def _rademacher(seeds: Sequence[int], step: int, shape: tuple[int, ...], dtype: torch.dtype,
                device: torch.device | str) -> torch.Tensor:
    g = torch.Generator()
    out = torch.empty((len(seeds), *shape), dtype=torch.float64)
    for i, s in enumerate(seeds):
        g.manual_seed(int(s) + int(step))
        out[i] = torch.randint(0, 2, shape, generator=g).double() * 2 - 1
    return out.to(dtype=dtype, device=device)


def spsa_gradient(predictor: Predictor, batch: Batch, x: torch.Tensor, attack: Attack, truth: Truth,
                  budget: AttackBudget, seeds: Sequence[int], iteration: int) -> torch.Tensor:
    """Spall's SPSA estimate of d surrogate / d x (R, Th, 2) from forward passes only: the mean over
    ``budget.spsa_samples`` Rademacher directions v of (J(x + c v) - J(x - c v)) / (2 c) v, with
    c = ``budget.spsa_probe_m``. The probes are estimation points only; what is counted is x."""
    n, c = int(budget.spsa_samples), float(budget.spsa_probe_m)
    g = torch.zeros_like(x)
    for j in range(n):
        v = _rademacher(seeds, iteration * n + j, tuple(x.shape[1:]), x.dtype, x.device)
        up = _evaluate(predictor, batch, x + c * v, attack, truth, budget.eot_samples)[1]
        down = _evaluate(predictor, batch, x - c * v, attack, truth, budget.eot_samples)[1]
        g = g + ((up - down) / (2 * c)).to(x.dtype)[:, None, None] * v
    return g / n


def resolve_attack(attack: Attack | type[Attack] | str) -> Attack:
    """An Attack instance from an instance, a subclass or a registered name."""
    if isinstance(attack, str):
        from trajrobust.registry import ATTACKS

        attack = ATTACKS.get(attack)
    if isinstance(attack, type):
        if not issubclass(attack, Attack):
            raise TypeError(f"{attack!r} is not a subclass of trajrobust.api.Attack")
        attack = attack()
    if not isinstance(attack, Attack):
        raise TypeError(f"expected an Attack, its class or its registered name, got {type(attack).__name__}")
    return attack


def truth_of(batch: Batch) -> Truth:
    """The benign truth of a batch (directions of travel from the benign history, docs/METHOD.md §2)."""
    return directions(batch.fut, batch.hist[:, -1], batch.heading, batch.hist[:, -2])


def attack_success(attack: Attack, benign_metric: torch.Tensor, adv_metric: torch.Tensor, tau: float = 0.5,
                   absolute: float | None = None) -> torch.Tensor:
    """(B,) bool: did the attack succeed (docs/METHOD.md §3, "Success")?

    Default (ours): the attacked metric moved by more than ``tau`` metres in the attacked direction,
    ``sign * (adv - benign) > tau`` with ``sign = attack.metric_sign``. With ``absolute`` set, the
    paper's reading instead: ``sign * adv > absolute``. NaN metrics (no direction of travel) are
    never a success.
    """
    sign = float(attack.metric_sign)
    adv = adv_metric.double()
    if absolute is not None:
        return (sign * adv > absolute) & torch.isfinite(adv)
    gain = sign * (adv - benign_metric.double())
    return (gain > tau) & torch.isfinite(gain)


def _modules(predictor: object) -> list[torch.nn.Module]:
    if isinstance(predictor, torch.nn.Module):
        return [predictor]
    found = []
    for attr in ("model", "module", "net"):
        m = getattr(predictor, attr, None)
        if isinstance(m, torch.nn.Module):
            found.append(m)
    return found


@contextmanager
def eval_mode(predictor: object) -> Iterator[None]:
    """Put the predictor's model(s) in eval mode; restore every submodule's mode afterwards.

    Works for an ``nn.Module`` or an object with a ``model`` attribute (e.g. ``DefendedPredictor``).
    """
    roots = _modules(predictor)
    saved = [(m, m.training) for root in roots for m in root.modules()]
    for root in roots:
        root.eval()
    try:
        yield
    finally:
        for m, mode in saved:
            m.training = mode


# ---------------------------------------------------------------------------------------------
# The optimiser
