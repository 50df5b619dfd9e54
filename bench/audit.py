"""The robustness audit: an attack ensemble with worst-case scoring and gradient-masking checks.

RobustBench's lesson (Croce et al. 2021; AutoAttack, Croce & Hein 2020): one white-box attack
overestimates robustness, and defenses win by hiding gradients. For each objective (the paper's
ADE, lateral and longitudinal attacks) the audit runs every member on the same scenarios (the
evaluation budget's seeded subset) and keeps, per scenario, the worst case: the largest attacked
metric (in the attack's direction) among the members' perturbations that pass the bound and the
limits as they are. Members (``MEMBERS``; docs/THREAT_MODEL.md "The audit"):

- ``pgd``: the default evaluation attack (projected optimiser, ours; trajrobust.attacks.pgd).
- ``zhang``: Zhang et al.'s literal optimiser (CVPR 2022, ``prediction/attack/gradient.py``).
- ``sign``: scale-free: sign steps (Madry et al. 2018) with the projected optimiser's halving step
  schedule (APGD's rule) and no absolute gradient-sum stop, so a small input gradient cannot end
  the attack early.
- ``expected``: score-aware: the objective in expectation over the mode probabilities
  (:class:`~trajrobust.attacks.score_aware.ExpectedObjective`), so the attack also pushes the
  scores that pick the top mode.
- ``spsa``: gradient-free: the projected optimiser stepping along Spall's SPSA estimate (forward
  passes only; Uesato et al. 2018 use it to expose gradient masking).
- ``eot``: for defenses that declare ``randomized``: the objective averaged over
  ``eot_samples`` forward passes (Athalye et al. 2018).

Masking checks, per objective (RobustBench marks entries that fail such checks):
``gradient_free_stronger`` (SPSA's mean beats the best gradient member's by more than
``margin_m``), ``budget_not_saturated`` (the default attack's curve still gains more than
``rising_share`` of its total gain over the last quarter of its iterations) and
``gradient_mismatch`` (finite differences of the objective along random smooth directions
disagree with autograd's directional derivative: median relative error above
``fd_tolerance``).
"""

from __future__ import annotations

import io
import json
import math
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import pandas as pd
import torch

from trajrobust.api import Attack, Defense, ScenarioSet
from trajrobust.io import atomic_write_bytes, atomic_write_figure, atomic_write_text
from trajrobust.presets import AttackBudget

OBJECTIVES = ("ade", "lateral", "longitudinal")
GRADIENT_FREE = ("spsa",)


@dataclass(frozen=True)
class Member:
    """One attack of the ensemble: the objective's registered attack, maybe score-aware, under the
    evaluation budget with ``budget`` fields replaced."""

    name: str
    source: str
    budget: dict[str, Any] = field(default_factory=dict)
    score_aware: bool = False
    randomized_only: bool = False  # only for defenses that declare ``randomized``

    def budget_for(self, base: AttackBudget) -> AttackBudget:
        fields = dict(self.budget)
        if fields.get("patience") == "iterations":  # no stall stop before the budget is spent
            fields["patience"] = int(base.iterations)
        return replace(base, **fields)

    def attack_for(self, objective: str) -> Attack:
        from trajrobust.attacks.score_aware import ExpectedObjective
        from trajrobust.registry import ATTACKS

        base = ATTACKS.get(objective)()
        return ExpectedObjective(base) if self.score_aware else base


MEMBERS: tuple[Member, ...] = (
    Member("pgd", "the default evaluation attack (projected optimiser, ours)"),
    Member("zhang", "Zhang et al., CVPR 2022, prediction/attack/gradient.py", {"optimizer": "zhang"}),
    Member("sign", "sign steps (Madry et al. 2018), halving schedule (Croce & Hein 2020), no gradient-sum stop",
           {"sign_gradient": True, "min_grad_sum": 0.0, "patience": "iterations"}),
    Member("expected", "score-aware: objective expected under the mode probabilities (ours)",
           {"min_grad_sum": 0.0}, score_aware=True),
    Member("spsa", "gradient-free: SPSA (Spall 1992; Uesato et al. 2018) in the projected optimiser",
           {"gradient": "spsa", "restarts": 1, "min_grad_sum": 0.0}),
    Member("eot", "expectation over transformation (Athalye et al. 2018), randomised defenses only",
           {"eot_samples": 8}, randomized_only=True),
)


@dataclass(frozen=True)
class AuditSettings:
    """The audit's own options (all ours; docs/THREAT_MODEL.md "The audit")."""

    members: tuple[str, ...] = tuple(m.name for m in MEMBERS)
    objectives: tuple[str, ...] = OBJECTIVES
    margin_m: float = 0.1  # gradient-free beats every gradient member by more than this: flagged
    rising_share: float = 0.05  # the default attack still gains this share of its total in its last quarter
    fd_scenarios: int = 16  # finite-difference check: scenarios, directions each, probe length
    fd_directions: int = 4
    fd_step_m: float = 0.01
    fd_tolerance: float = 0.5  # median relative error above this: flagged

    def __post_init__(self) -> None:
        known = {m.name for m in MEMBERS}
        bad = [m for m in self.members if m not in known]
        if bad:
            raise ValueError(f"unknown audit member(s) {', '.join(bad)}; valid: {', '.join(sorted(known))}")
        if "pgd" not in self.members:
            raise ValueError("the audit needs its 'pgd' member (the default attack the checks compare with)")
        numbers = {"margin_m": self.margin_m, "rising_share": self.rising_share, "fd_step_m": self.fd_step_m,
                   "fd_tolerance": self.fd_tolerance}
        bad = [f"{k}={v!r}" for k, v in numbers.items() if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0)]
        if bad or not self.fd_step_m > 0:
            raise ValueError(f"audit settings need finite numbers >= 0 (fd_step_m > 0), got {', '.join(bad) or 'fd_step_m=0'}")


def members_for(defense: Defense, settings: AuditSettings) -> list[Member]:
    """The members that apply to ``defense`` (EOT only for randomised ones), in ``MEMBERS`` order."""
    chosen = set(settings.members)
    return [m for m in MEMBERS if m.name in chosen and (not m.randomized_only or defense.randomized)]


# ---------------------------------------------------------------------------------------------
# Checks

def _smooth_directions(n_rows: int, t_hist: int, generator: torch.Generator) -> torch.Tensor:
    """(n, Th, 2) random smooth directions (a few sinusoids), the most-moved frame at 1 m."""
    from trajrobust.defenses.transforms import smooth_random_curves

    curves = smooth_random_curves(n_rows, t_hist, 1.0, generator).double()
    return curves / torch.linalg.vector_norm(curves, dim=-1).amax(-1).clamp_min(1e-12)[:, None, None]


def gradient_check(predictor: Any, test_set: ScenarioSet, objective: str, settings: AuditSettings, *, seed: int,
                   num_scales: int, device: torch.device | str) -> dict[str, Any]:
    """Autograd's directional derivative of the objective vs a central finite difference.

    On the first ``fd_scenarios`` scenarios with a future (benign history), along
    ``fd_directions`` random smooth directions v each: fd = (J(x + h v) - J(x - h v)) / 2h and
    ad = grad J(x) . v; relative error |fd - ad| / max(|fd|, |ad|, 1e-6). A detached or rounded
    branch gives ad = 0 where fd is not.
    """
    from trajrobust.attacks.pgd import eval_mode, truth_of
    from trajrobust.batch import collate
    from trajrobust.registry import ATTACKS

    attack = ATTACKS.get(objective)()
    scen = [s for s in test_set.scenarios if s.has_future][: settings.fd_scenarios]
    if not scen:
        return {"median_rel_error": float("nan"), "rel_errors": []}
    batch = collate(scen, num_scales=num_scales).to(device)
    truth = truth_of(batch)
    g = torch.Generator().manual_seed(int(seed))
    h = float(settings.fd_step_m)
    errors: list[float] = []
    with eval_mode(predictor):
        for _ in range(int(settings.fd_directions)):
            v = _smooth_directions(batch.size, batch.hist.shape[1], g).to(batch.hist.dtype).to(device)
            x = batch.hist.detach().clone().requires_grad_(True)
            with torch.enable_grad():
                obj = attack.objective(predictor(batch, x).top(), truth)
                (grad,) = torch.autograd.grad(obj.sum(), x, allow_unused=True)
            grad = torch.zeros_like(x) if grad is None else grad
            ad = (grad.double() * v.double()).sum(dim=(1, 2))
            with torch.no_grad():
                up = attack.objective(predictor(batch, batch.hist + h * v).top(), truth).double()
                down = attack.objective(predictor(batch, batch.hist - h * v).top(), truth).double()
            fd = (up - down) / (2 * h)
            rel = (fd - ad).abs() / torch.maximum(torch.maximum(fd.abs(), ad.abs()), torch.tensor(1e-6, dtype=fd.dtype))
            errors += [float(e) for e in rel.cpu()]
    return {"median_rel_error": float(np.median(errors)), "rel_errors": errors}


def budget_rising(curve: np.ndarray, benign: float, share: float) -> bool:
    """Whether a mean curve (signed: larger = stronger) still gains more than ``share`` of its total
    gain over the benign value during the last quarter of its iterations."""
    if curve.size < 4:
        return False
    total = float(curve[-1] - benign)
    if not (total > 0):
        return False
    q = int(math.ceil(0.75 * curve.size)) - 1
    return float(curve[-1] - curve[q]) > share * total


# ---------------------------------------------------------------------------------------------
# The audit

@dataclass
class AuditResult:
    """Per objective: ``summary`` rows (one per member, plus ``worst``), the flags, the curves;
    ``records`` one row per scenario, objective and member (plus ``worst``)."""

    defense: str
    summary: pd.DataFrame
    records: pd.DataFrame
    flags: dict[str, dict[str, bool]]
    checks: dict[str, dict[str, Any]]
    curves: dict[str, dict[str, dict[str, list[float]]]]  # objective -> member -> {"iterations", "restarts"}
    settings: dict[str, Any]
    seconds: float

    @property
    def flagged(self) -> bool:
        return any(any(f.values()) for f in self.flags.values())

    def worst(self, objective: str) -> float:
        row = self.summary[(self.summary.objective == objective) & (self.summary.member == "worst")]
        return float(row["attacked"].iloc[0])

    def to_json(self) -> dict[str, Any]:
        return {"defense": self.defense, "summary": self.summary.to_dict(orient="records"), "flags": self.flags,
                "checks": {o: {k: v for k, v in c.items() if k != "rel_errors"} for o, c in self.checks.items()},
                "curves": self.curves, "settings": self.settings, "seconds": self.seconds, "flagged": self.flagged}


def run_audit(predictor: Any, defense: Defense, test_set: ScenarioSet, budget: AttackBudget, *, seed: int,
              batch_size: int, num_scales: int, device: torch.device | str, tau_m: float = 0.5,
              settings: AuditSettings | None = None, progress: bool = True) -> AuditResult:
    """Run the ensemble on ``predictor`` (the defense's whole inference path); see the module doc.

    Every member uses the same seeded subset and keyed starts (``seed``), so the audit repeats."""
    from trajrobust.evaluate import evaluate_attack

    settings = settings or AuditSettings()
    members = members_for(defense, settings)
    t0 = time.time()
    records, summary, flags, checks, curves = [], [], {}, {}, {}
    for objective in settings.objectives:
        per_member: dict[str, pd.DataFrame] = {}
        curves[objective] = {}
        sign = float(members[0].attack_for(objective).metric_sign)  # every member judges by the same metric
        for m in members:
            mb = m.budget_for(budget)
            t1 = time.time()
            out = evaluate_attack(predictor, test_set, m.attack_for(objective), mb, seed=seed, batch_size=batch_size,
                                  num_scales=num_scales, device=device, tau_m=tau_m, progress=progress, audit=True)
            rec = out.records.assign(objective=objective, member=m.name, seconds=time.time() - t1)
            per_member[m.name] = rec
            curves[objective][m.name] = {
                "iterations": [float(x) for x in np.nanmean(out.arrays["metric_by_iteration"], axis=0)] if len(rec) else [],
                "restarts": [float(x) for x in np.nanmean(out.arrays["metric_by_restarts"], axis=0)] if len(rec) else [],
                "sign": sign}
        worst = _worst_case(per_member, sign, tau_m)
        records += list(per_member.values()) + [worst]
        summary += _summarise(objective, per_member, worst, sign)
        # finite differences of a randomised path measure its noise, not masking: skipped there
        checks[objective] = ({"median_rel_error": float("nan"), "rel_errors": [], "skipped": "randomized defense"}
                             if defense.randomized else
                             gradient_check(predictor, test_set, objective, settings, seed=seed, num_scales=num_scales,
                                            device=device))
        flags[objective] = _flags(objective, summary, curves[objective], checks[objective], per_member, sign, settings)
    return AuditResult(defense=defense.name, summary=pd.DataFrame(summary), records=pd.concat(records, ignore_index=True),
                       flags=flags, checks=checks, curves=curves,
                       settings={**asdict(settings), "members": [m.name for m in members],
                                 "sources": {m.name: m.source for m in members}, "budget": budget.to_json()},
                       seconds=time.time() - t0)


def _worst_case(per_member: dict[str, pd.DataFrame], sign: float, tau_m: float) -> pd.DataFrame:
    """Per scenario, the member whose feasible perturbation gives the largest signed attacked
    metric (members in order: the first wins ties); an infeasible perturbation never counts."""
    names = list(per_member)
    first = per_member[names[0]]
    signed = np.stack([np.where(per_member[n]["feasible"].to_numpy(), sign * per_member[n]["attack_metric_adv"].to_numpy(),
                                -np.inf) for n in names])  # (members, scenarios)
    for n in names[1:]:
        if list(per_member[n]["scenario_id"]) != list(first["scenario_id"]):
            raise RuntimeError(f"audit member {n!r} attacked other scenarios than {names[0]!r}")
    benign_signed = sign * first["attack_metric_benign"].to_numpy()
    signed = np.vstack([signed, benign_signed[None]])  # the benign history is always a feasible option
    signed = np.where(np.isnan(signed), -np.inf, signed)  # no direction of travel: no value, never the max
    pick = np.argmax(signed, axis=0)
    best = signed[pick, np.arange(signed.shape[1])]
    winner = np.where(np.isfinite(best), np.array(names + ["benign"])[pick], "none")
    adv = np.where(np.isfinite(best), sign * best, np.nan)
    worst = first[["scenario_id", "index", "group", "attack", "objective", "attack_metric_benign"]].copy()
    worst["member"], worst["winner"], worst["attack_metric_adv"] = "worst", winner, adv
    worst["success"] = sign * (adv - worst["attack_metric_benign"].to_numpy()) > tau_m
    worst["feasible"] = True
    return worst


def _summarise(objective: str, per_member: dict[str, pd.DataFrame], worst: pd.DataFrame, sign: float) -> list[dict[str, Any]]:
    rows = []
    wins = worst["winner"].value_counts()
    for name, rec in [*per_member.items(), ("worst", worst)]:
        rows.append({"objective": objective, "member": name, "scenarios": len(rec),
                     "benign": float(rec["attack_metric_benign"].mean()),
                     "attacked": float(rec["attack_metric_adv"].mean()),
                     "added": float(sign * (rec["attack_metric_adv"] - rec["attack_metric_benign"]).mean()),
                     "success_rate": float(rec["success"].mean()),
                     "infeasible": int((~rec["feasible"].astype(bool)).sum()),
                     "wins": int(wins.get(name, 0)) if name != "worst" else int(len(worst) - wins.get("benign", 0) - wins.get("none", 0)),
                     "seconds": float(rec["seconds"].iloc[0]) if "seconds" in rec and len(rec) else 0.0})
    return rows


def _flags(objective: str, summary: list[dict[str, Any]], curves: dict[str, dict[str, list[float]]],
           check: dict[str, Any], per_member: dict[str, pd.DataFrame], sign: float,
           settings: AuditSettings) -> dict[str, bool]:
    mean = {r["member"]: sign * r["attacked"] for r in summary if r["objective"] == objective}
    gradient_members = [n for n in per_member if n not in GRADIENT_FREE]
    free = [n for n in per_member if n in GRADIENT_FREE]
    best_gradient = max(mean[n] for n in gradient_members)
    stronger = bool(free) and max(mean[n] for n in free) > best_gradient + settings.margin_m
    benign = sign * float(per_member["pgd"]["attack_metric_benign"].mean())
    curve = sign * np.asarray(curves["pgd"]["iterations"], dtype=float)
    return {"gradient_free_stronger": bool(stronger),
            "budget_not_saturated": budget_rising(curve, benign, settings.rising_share),
            # a check that could not be computed (NaN) failed; one skipped by design (randomized) is not run
            "gradient_mismatch": "skipped" not in check and not float(check["median_rel_error"]) <= settings.fd_tolerance}


# ---------------------------------------------------------------------------------------------
# Output

def render_markdown(result: AuditResult, title: str = "") -> str:
    """The per-member table with the worst case and the flags."""
    lines = [f"# Audit: {title or result.defense}", "",
             "Attacked metric (mean over the scenarios; ADE in m, lateral / longitudinal signed m), its",
             "increase over benign in the attack's direction, success rate, and how often the member",
             "gave the worst case. `worst` = per scenario, the strongest feasible member.", "",
             "| objective | member | attacked | added | success | worst-case wins | infeasible | s |",
             "|---|---|---|---|---|---|---|---|"]
    for r in result.summary.to_dict(orient="records"):
        name = f"**{r['member']}**" if r["member"] == "worst" else r["member"]
        lines.append(f"| {r['objective']} | {name} | {r['attacked']:.3f} | {r['added']:.3f} | {r['success_rate']:.2f} | "
                     f"{r['wins']}/{r['scenarios']} | {r['infeasible']} | {r['seconds']:.1f} |")
    lines += ["", "Gradient-masking checks (True = flagged):", "",
              "| objective | gradient-free stronger | budget not saturated | FD vs autograd (median rel. error) |",
              "|---|---|---|---|"]
    for o, f in result.flags.items():
        lines.append(f"| {o} | {f['gradient_free_stronger']} | {f['budget_not_saturated']} | "
                     f"{f['gradient_mismatch']} ({result.checks[o]['median_rel_error']:.3f}) |")
    lines += ["", f"Members: " + "; ".join(f"`{k}`: {v}" for k, v in result.settings["sources"].items()),
              f"Verdict: {'FLAGGED (possible gradient masking or too small a budget)' if result.flagged else 'no flag'}; "
              f"{result.seconds:.0f} s.", ""]
    return "\n".join(lines)


def plot_curves(curves: dict[str, dict[str, dict[str, list[float]]]], path: str | Path, title: str = "") -> Path:
    """Budget curves: the attacked metric vs iterations and vs restarts, per objective and member."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    objectives = list(curves)
    fig, axes = plt.subplots(2, len(objectives), figsize=(4.2 * len(objectives), 6.4), squeeze=False)
    for j, o in enumerate(objectives):
        for name, c in curves[o].items():
            it = c["iterations"]
            if it:
                axes[0, j].plot(range(1, len(it) + 1), it, label=name, marker="." if len(it) < 30 else None)
            rs = c["restarts"]
            if rs:
                axes[1, j].plot(range(1, len(rs) + 1), rs, label=name, marker="o")
        axes[0, j].set_title(f"{o} attack")
        axes[0, j].set_xlabel("iterations")
        axes[1, j].set_xlabel("restarts")
        axes[1, j].xaxis.get_major_locator().set_params(integer=True)
        unit = "ADE (m)" if o == "ade" else f"{o} deviation (m)"
        axes[0, j].set_ylabel(unit)
        axes[1, j].set_ylabel(unit)
        axes[0, j].grid(alpha=0.3)
        axes[1, j].grid(alpha=0.3)
    axes[0, 0].legend(fontsize=8)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    path = atomic_write_figure(path, fig, dpi=110)
    plt.close(fig)
    return path


def write_audit(result: AuditResult, out_dir: str | Path, title: str = "") -> list[Path]:
    """audit.json, audit.md, records.parquet and budget.png under ``out_dir``."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = [out / "audit.json", out / "audit.md", out / "records.parquet"]
    # every file through a rename: never half-written, and a planted symlink is replaced, not followed
    atomic_write_text(paths[0], json.dumps(result.to_json(), indent=1, sort_keys=True) + "\n")
    atomic_write_text(paths[1], render_markdown(result, title))
    buf = io.BytesIO()
    result.records.to_parquet(buf, index=False)
    atomic_write_bytes(paths[2], buf.getvalue())
    paths.append(plot_curves(result.curves, out / "budget.png", title))
    return paths


def member_names() -> Sequence[str]:
    return [m.name for m in MEMBERS]
