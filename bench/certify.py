"""Certified robustness of any trained defense by randomised smoothing (docs/CERTIFIED.md).

Per scenario of the preset's seeded evaluation subset (:func:`trajrobust.evaluate.attack_population`),
the smoothed predictor (:mod:`trajrobust.smoothed`) draws N noisy top-1 trajectories; per l2 radius
r of the history perturbation, every output coordinate gets a certified lower and upper bound
(:mod:`trajrobust.certbounds`: order statistics for the median, Hoeffding and the Lipschitz bound for
the clamped mean), and from that box the certified bounds on ADE, lateral and longitudinal deviation
as :mod:`trajrobust.metrics` computes them. The bounds of one scenario hold together with
probability at least 1 - alpha: alpha is split (Bonferroni) over both sides of its 2 x Tf coordinates.
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, replace
from typing import Any

import numpy as np
import pandas as pd
import torch
from tqdm.auto import tqdm

from trajrobust.api import ScenarioSet
from trajrobust.certbounds import box_metric_bounds, clamped_mean_bounds, median_bounds, order_indices
from trajrobust.evaluate import attack_population, truth_of
from trajrobust.metrics import per_scenario
from trajrobust.predictor import DefendedPredictor
from trajrobust.presets import AttackBudget
from trajrobust.progress import bar_disabled
from trajrobust.smoothed import AGGREGATES, SmoothedPredictor, aggregate
from trajrobust.train import batches

DEFAULT_RADII = (0.1, 0.25, 0.5, 1.0)
# sigma and N: docs/CERTIFIED.md "Choosing sigma and N" (measured by scripts/bench_certify.py)
DEFAULT_SIGMA_M = 0.5
DEFAULT_SAMPLES = 512
DEFAULT_ALPHA = 0.001


@dataclass(frozen=True)
class CertifySettings:
    """The certification's options (all ours; docs/CERTIFIED.md)."""

    sigma_m: float = DEFAULT_SIGMA_M
    samples: int = DEFAULT_SAMPLES
    alpha: float = DEFAULT_ALPHA  # one scenario's bounds hold together with probability >= 1 - alpha
    radii_m: tuple[float, ...] = DEFAULT_RADII
    aggregate: str = "median"
    clamp_m: float | None = None  # the clamped mean's half-width around the anchor (None: speed limit x horizon)
    within_m: float = 2.0  # a scenario is "certified within" this ADE when its ADE bound is at most it
    chunk_rows: int = 1024  # noisy rows per forward pass

    def __post_init__(self) -> None:
        if self.aggregate not in AGGREGATES:
            raise ValueError(f"unknown aggregate {self.aggregate!r}; valid: {', '.join(AGGREGATES)}")
        if not (math.isfinite(self.sigma_m) and self.sigma_m > 0):
            raise ValueError(f"sigma must be a finite number of metres > 0, got {self.sigma_m!r}")
        if isinstance(self.samples, bool) or not isinstance(self.samples, int) or self.samples < 2:
            raise ValueError(f"samples must be a whole number >= 2, got {self.samples!r}")
        if not (0 < self.alpha < 1):
            raise ValueError(f"alpha must lie in (0, 1), got {self.alpha!r}")
        if not self.radii_m or any(not (math.isfinite(r) and r >= 0) for r in self.radii_m):
            raise ValueError(f"radii must be finite numbers of metres >= 0, got {self.radii_m!r}")
        if len({f"{r:g}" for r in self.radii_m}) != len(self.radii_m):  # records and metrics are keyed by radius
            raise ValueError(f"radii must differ from each other, got {self.radii_m!r}")
        if self.clamp_m is not None and not (self.clamp_m > 0):
            raise ValueError(f"clamp_m must be > 0 metres, got {self.clamp_m!r}")

    def alpha_each(self, t_fut: int) -> float:
        """One side of one coordinate: alpha over both sides of the 2 x Tf coordinates (Bonferroni)."""
        return self.alpha / (4 * int(t_fut))


def default_clamp_m(test_set: ScenarioSet) -> float:
    """Half-width of the clamped mean's box: the farthest the dataset's speed limit travels over the
    predicted horizon (a top-1 point farther from the last observed position is not physical)."""
    return float(test_set.limits.speed) * float(test_set.dt_s) * int(test_set.t_fut)


def bounds_of(draws: np.ndarray, radius_m: float, settings: CertifySettings, alpha_each: float,
              clamp_m: float | None) -> tuple[np.ndarray, np.ndarray]:
    """(lo, hi) (B, Tf, 2) of the smoothed output at any x + delta, ||delta||_2 <= r, from ``draws``
    (B, N, Tf, 2) at x."""
    s = np.moveaxis(draws, 1, -1)  # samples last
    if settings.aggregate == "median":
        return median_bounds(s, radius_m, settings.sigma_m, alpha_each)
    return clamped_mean_bounds(s, radius_m, settings.sigma_m, alpha_each, -clamp_m, clamp_m)


@dataclass
class CertifyResult:
    """``records``: one row per scenario and radius; ``summary``: one row per radius."""

    records: pd.DataFrame
    summary: pd.DataFrame
    settings: dict[str, Any]
    seconds: float
    counts: dict[str, int]

    def to_dict(self) -> dict[str, Any]:
        """The per-defense certified summary (for a leaderboard column, a card or a site)."""
        rows = {f"{r['radius_m']:g}": {k: v for k, v in r.items() if k != "radius_m"}
                for r in self.summary.to_dict(orient="records")}
        first = self.summary.iloc[0] if len(self.summary) else {}
        return {"settings": self.settings, "scenarios": int(self.counts.get("scenarios", 0)),
                "benign_ade_smoothed": float(first.get("benign_ade_smoothed", float("nan"))),
                "benign_ade_base": float(first.get("benign_ade_base", float("nan"))),
                "radii": rows, "seconds": self.seconds, "seconds_per_scenario":
                    self.seconds / max(int(self.counts.get("scenarios", 0)), 1)}


def certify_batch(smoothed: SmoothedPredictor, b: Any, settings: CertifySettings, clamp_m: float | None
                  ) -> list[dict[str, Any]]:
    """One batch's records: per scenario with a future and radius, the smoothed and base benign
    metrics and the certified bounds."""
    truth = truth_of(b)
    with torch.no_grad():
        base = smoothed.base(b, b.hist).top().double()
        draws = smoothed.draws(b, b.hist, purpose="certify").double()
        point = aggregate(draws, settings.aggregate, smoothed.clamp_range(draws))
        mb = per_scenario(base, base[:, None], truth)
        ms = per_scenario(point, point[:, None], truth)
    fut, u, n = (truth.fut.double().cpu().numpy(), truth.u.double().cpu().numpy(), truth.n.double().cpu().numpy())
    valid = truth.dir_valid.cpu().numpy()
    d = draws.cpu().numpy()
    alpha_each = settings.alpha_each(fut.shape[1])
    rows = []
    for r in settings.radii_m:
        lo, hi = bounds_of(d, float(r), settings, alpha_each, clamp_m)
        m = box_metric_bounds(lo, hi, fut, u, n, valid)
        width = (hi - lo).reshape(len(lo), -1).max(-1)
        for k in range(b.size):
            rows.append({"scenario_id": b.scenario_id[k], "radius_m": float(r),
                         "base_ade": float(mb["ade"][k]), "smoothed_ade": float(ms["ade"][k]),
                         "smoothed_lateral": float(ms["lateral"][k]),
                         "smoothed_longitudinal": float(ms["longitudinal"][k]),
                         **{name: float(v[k]) for name, v in m.items()},
                         "box_max_width_m": float(width[k]), "bounded": bool(np.isfinite(width[k])),
                         "certified_within": bool(m["ade_upper"][k] <= settings.within_m)})
    return rows


def certify(predictor: Any, test_set: ScenarioSet, budget: AttackBudget, settings: CertifySettings, *, seed: int,
            batch_size: int, num_scales: int, device: torch.device | str, scenarios: int | None = None,
            progress: bool = True) -> CertifyResult:
    """Certify ``predictor`` (a defense's whole inference path) on the seeded subset an evaluation
    attack under ``budget`` draws (``scenarios``: that many instead of the budget's subset)."""
    t0 = time.time()
    if scenarios is not None:
        budget = replace(budget, subset=int(scenarios))
    idx, n_usable, n_over, _ = attack_population(test_set, budget, seed)
    clamp_m = (settings.clamp_m or default_clamp_m(test_set)) if settings.aggregate == "mean" else None
    smoothed = SmoothedPredictor(predictor, settings.sigma_m, settings.samples, how=settings.aggregate, seed=seed,
                                 clamp_m=clamp_m, chunk_rows=settings.chunk_rows)
    sub = ScenarioSet(**{**test_set.__dict__, "scenarios": [test_set.scenarios[i] for i in idx]})
    position = {test_set.scenarios[i].scenario_id: int(i) for i in idx}
    rows: list[dict[str, Any]] = []
    smoothed.eval()
    with tqdm(total=len(sub), desc=f"certify (N={settings.samples})", leave=False, disable=bar_disabled(progress)) as bar:
        for _, b in batches(sub, batch_size, num_scales, device=device):
            rows += certify_batch(smoothed, b, settings, clamp_m)
            bar.update(b.size)
    rec = pd.DataFrame(rows)
    if len(rec):
        rec.insert(1, "index", rec["scenario_id"].map(position).astype(int))
        rec = rec.sort_values(["index", "radius_m"], kind="mergesort").reset_index(drop=True)  # not by batch
    seconds = time.time() - t0
    counts = {"scenarios": int(len(idx)), "usable": int(n_usable), "over_limits": int(n_over)}
    doc = {**asdict(settings), "radii_m": list(settings.radii_m), "clamp_m": clamp_m,
           "alpha_each": settings.alpha_each(test_set.t_fut), "seed": int(seed), "t_hist": int(test_set.t_hist),
           "order_statistics": {f"{r:g}": list(order_indices(settings.samples, float(r), settings.sigma_m,
                                                             settings.alpha_each(test_set.t_fut)))
                                for r in settings.radii_m} if settings.aggregate == "median" else None}
    return CertifyResult(records=rec, summary=summarise(rec, settings), settings=doc, seconds=seconds, counts=counts)


def summarise(rec: pd.DataFrame, settings: CertifySettings) -> pd.DataFrame:
    """One row per radius: the means over scenarios of each bound (infinite where any scenario has
    no finite bound), the share certified within ``within_m`` and with a finite box, and the
    smoothed and base models' benign ADE on the same scenarios."""
    out = []
    for r in settings.radii_m:
        g = rec[rec["radius_m"] == float(r)] if len(rec) else rec
        row: dict[str, Any] = {"radius_m": float(r), "scenarios": int(len(g))}
        for c in ("ade_upper", "ade_lower", "lateral_upper", "lateral_lower", "longitudinal_upper",
                  "longitudinal_lower"):
            row[c] = float(g[c].mean()) if len(g) else float("nan")  # NaN directions are skipped, inf is kept
        row["certified_within"] = float(g["certified_within"].mean()) if len(g) else float("nan")
        row["bounded_share"] = float(g["bounded"].mean()) if len(g) else float("nan")
        row["benign_ade_smoothed"] = float(g["smoothed_ade"].mean()) if len(g) else float("nan")
        row["benign_ade_base"] = float(g["base_ade"].mean()) if len(g) else float("nan")
        out.append(row)
    return pd.DataFrame(out)


def batch_size_for(preset: Any, settings: CertifySettings) -> int:
    """Scenarios per batch: the preset's evaluation batch, at most ``chunk_rows`` noisy rows (the
    bounds do not depend on it: the noise is keyed per scenario)."""
    return max(1, min(preset.eval_batch_size, settings.chunk_rows // settings.samples or 1))


def settings_from(logged: dict[str, Any]) -> CertifySettings:
    """The settings a run logged (its ``certify.json``'s ``settings``), lists back to tuples."""
    from dataclasses import fields

    names = {f.name for f in fields(CertifySettings)}
    return CertifySettings(**{k: tuple(v) if isinstance(v, list) else v for k, v in logged.items() if k in names})


def certify_cell(runner: Any, defense: str, train_attack: str, settings: CertifySettings | None = None,
                 scenarios: int | None = None) -> CertifyResult:
    """Train or load ``defense``'s model through ``runner`` (``bench run``'s model keys and cache) and
    certify it on the preset's evaluation subset of the test split."""
    settings = settings or CertifySettings()
    predictor = DefendedPredictor(runner.model(defense, train_attack), runner.defense(defense))
    p = runner.preset
    return certify(predictor, runner.split("test"), p.eval_attack, settings, seed=runner.cfg.seed,
                   batch_size=batch_size_for(p, settings),
                   num_scales=p.model.num_scales, device=runner.device, scenarios=scenarios,
                   progress=runner.cfg.progress)


def certified_summary(runner: Any, cells: list[tuple[str, str]], settings: CertifySettings | None = None,
                      scenarios: int | None = None) -> dict[str, dict[str, Any]]:
    """``{defense or defense/train_attack: CertifyResult.to_dict()}`` for each (defense, train
    attack) cell (the reports read the ``certify`` runs instead: trajrobust.report.certified)."""
    out = {}
    for defense, train_attack in cells:
        name = defense if train_attack in ("none", "") else f"{defense}/{train_attack}"
        out[name] = certify_cell(runner, defense, train_attack, settings, scenarios).to_dict()
    return out
