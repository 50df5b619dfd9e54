"""Certified bounds of a smoothed regression output, from the samples of its noisy forward passes
(docs/CERTIFIED.md). Pure statistics: numpy only, scipy where it is installed.

Median (percentile) smoothing, Chiang et al. 2020 ("Detection as Regression: Certified Object
Detection by Median Smoothing", Theorems 1 and 2): for a scalar output f and Gaussian noise of scale
sigma, h_p(x) = sup{y : P(f(x + e) <= y) <= p} satisfies, for every ||delta||_2 <= r,

    h_{p_lo}(x) <= h_p(x + delta) <= h_{p_hi}(x),   p_lo/hi = Phi(Phi^-1(p) -/+ r / sigma),

and with N sorted samples X_(1) <= ... <= X_(N) at x, X_(l) <= h_{p_lo}(x) and X_(u) >= h_{p_hi}(x)
each hold with probability at least 1 - a, for l = the a-quantile of Binomial(N, p_lo) and u = the
(1 - a)-quantile of Binomial(N, p_hi) plus one (1-based; l = 0 or u > N: no finite bound).

Clamped mean (Bahari et al., CVPR 2025, mean smoothing of a bounded output; the Lipschitz property
of Salman et al. 2019): for f clamped to [a, b], sigma * Phi^-1((g - a) / (b - a)) of the mean g
is 1-Lipschitz, and Hoeffding's inequality bounds g(x) from the samples.
"""

from __future__ import annotations

import math

import numpy as np

try:  # scipy's exact quantiles where installed; the numpy fallbacks below agree with them
    from scipy import stats as _stats
except ImportError:  # pragma: no cover - exercised by tests that hide scipy
    _stats = None


def norm_cdf(x: np.ndarray | float) -> np.ndarray:
    """Phi, the standard normal CDF."""
    x = np.asarray(x, dtype=np.float64)
    if _stats is not None:
        return _stats.norm.cdf(x)
    return 0.5 * (1.0 + np.vectorize(math.erf)(x / math.sqrt(2.0)))


def norm_ppf(p: np.ndarray | float) -> np.ndarray:
    """Phi^-1 (-inf at 0, +inf at 1)."""
    p = np.asarray(p, dtype=np.float64)
    if _stats is not None:
        return _stats.norm.ppf(p)
    out = np.empty(p.shape)
    for i, v in np.ndenumerate(p):
        if v <= 0.0 or v >= 1.0:
            out[i] = -math.inf if v <= 0.0 else math.inf
            continue
        lo, hi = -40.0, 40.0
        for _ in range(200):  # bisection on the CDF: slow, but exact to float precision
            mid = 0.5 * (lo + hi)
            lo, hi = (mid, hi) if float(norm_cdf(mid)) < v else (lo, mid)
        out[i] = 0.5 * (lo + hi)
    return out


def binom_quantile(q: float, n: int, p: float) -> int:
    """The smallest k in 0..n with P(Binomial(n, p) <= k) >= q."""
    if not (0.0 <= q <= 1.0 and 0.0 <= p <= 1.0 and n >= 0):
        raise ValueError(f"binom_quantile needs 0 <= q, p <= 1 and n >= 0, got q={q}, n={n}, p={p}")
    if _stats is not None:
        return int(_stats.binom.ppf(q, n, p))
    if p == 0.0:
        return 0
    if p == 1.0:
        return n if q > 0 else 0
    k = np.arange(n + 1)
    logpmf = (np.array([math.lgamma(n + 1) - math.lgamma(i + 1) - math.lgamma(n - i + 1) for i in k])
              + k * math.log(p) + (n - k) * math.log1p(-p))
    cdf = np.cumsum(np.exp(logpmf - logpmf.max())) * math.exp(logpmf.max())
    # scipy's ppf allows for rounding the same way: a CDF within 1e-10 of q counts as reaching it
    hit = np.nonzero(cdf >= q * (1 - 1e-10))[0]
    return int(hit[0]) if hit.size else n


def percentile_levels(radius_m: float, sigma_m: float, p: float = 0.5) -> tuple[float, float]:
    """(p_lo, p_hi) = Phi(Phi^-1(p) -/+ r / sigma): the percentiles at x that bound h_p at x + delta."""
    if not sigma_m > 0:
        raise ValueError(f"sigma must be > 0 metres, got {sigma_m!r}")
    z = float(norm_ppf(p))
    return float(norm_cdf(z - radius_m / sigma_m)), float(norm_cdf(z + radius_m / sigma_m))


def order_indices(n: int, radius_m: float, sigma_m: float, alpha_each: float,
                  p: float = 0.5) -> tuple[int, int]:
    """1-based order statistics (l, u) of ``n`` samples whose values bound h_p(x + delta) for every
    ||delta||_2 <= ``radius_m``, each side with probability >= 1 - ``alpha_each``. l = 0: no lower
    bound; u = n + 1: no upper bound."""
    p_lo, p_hi = percentile_levels(radius_m, sigma_m, p)
    lower = binom_quantile(alpha_each, n, p_lo)
    upper = binom_quantile(1.0 - alpha_each, n, p_hi) + 1
    return lower, min(upper, n + 1)


def median_bounds(samples: np.ndarray, radius_m: float, sigma_m: float,
                  alpha_each: float) -> tuple[np.ndarray, np.ndarray]:
    """Per output value, the certified (lower, upper) bound of the median-smoothed value at any
    x + delta, ||delta||_2 <= r. ``samples`` (..., N): the N noisy outputs along the last axis.
    Infinite where N is too small for the radius."""
    n = samples.shape[-1]
    l, u = order_indices(n, radius_m, sigma_m, alpha_each)
    s = np.sort(samples, axis=-1)
    lo = s[..., l - 1] if l >= 1 else np.full(s.shape[:-1], -np.inf)
    hi = s[..., u - 1] if u <= n else np.full(s.shape[:-1], np.inf)
    return lo, hi


def clamped_mean_bounds(samples: np.ndarray, radius_m: float, sigma_m: float, alpha_each: float,
                        low: np.ndarray | float, high: np.ndarray | float) -> tuple[np.ndarray, np.ndarray]:
    """The certified (lower, upper) bound of the mean of the outputs clamped to [low, high] at any
    x + delta, ||delta||_2 <= r: Hoeffding's interval of the mean at x (each side 1 - alpha_each),
    moved by r / sigma in Phi^-1 of its position within [low, high]."""
    n = samples.shape[-1]
    low, high = np.asarray(low, dtype=np.float64), np.asarray(high, dtype=np.float64)
    width = high - low
    mean = np.clip(samples, low[..., None], high[..., None]).mean(-1)
    margin = width * math.sqrt(math.log(1.0 / alpha_each) / (2.0 * n))
    with np.errstate(divide="ignore"):
        z_lo = norm_ppf(np.clip((mean - margin - low) / width, 0.0, 1.0))
        z_hi = norm_ppf(np.clip((mean + margin - low) / width, 0.0, 1.0))
    shift = radius_m / sigma_m
    return low + width * norm_cdf(z_lo - shift), low + width * norm_cdf(z_hi + shift)


# ---------------------------------------------------------------------------------------------
# From a box of positions to the metrics of docs/METHOD.md §2


def box_metric_bounds(lo: np.ndarray, hi: np.ndarray, fut: np.ndarray, u: np.ndarray, n: np.ndarray,
                      dir_valid: np.ndarray) -> dict[str, np.ndarray]:
    """Per scenario, the range of each metric over every trajectory inside the box [lo, hi]
    (B, Tf, 2), exactly as :mod:`trajrobust.metrics` computes it on a top-1 prediction p: ADE =
    mean_t ||p_t - s_t||; lateral = mean_t (p_t - s_t) . n_t and longitudinal = mean_t (p_t - s_t) . u_t,
    with the benign directions u_t, n_t of the truth (fixed under attack). The box's coordinates are
    independent, so each bound is attained: per step the farthest (nearest) corner, and for a linear
    metric the corner its direction picks. NaN directional bounds where ``dir_valid`` is False."""
    far = np.maximum(np.abs(lo - fut), np.abs(hi - fut))
    near = np.where((fut >= lo) & (fut <= hi), 0.0, np.minimum(np.abs(lo - fut), np.abs(hi - fut)))
    out = {"ade_upper": np.linalg.norm(far, axis=-1).mean(-1), "ade_lower": np.linalg.norm(near, axis=-1).mean(-1)}
    for name, d in (("lateral", n), ("longitudinal", u)):
        with np.errstate(invalid="ignore"):  # 0 * inf where a direction's component is 0: that term is 0
            top = np.where(d > 0, hi * d, np.where(d < 0, lo * d, 0.0)).sum(-1)
            bottom = np.where(d > 0, lo * d, np.where(d < 0, hi * d, 0.0)).sum(-1)
        ref = (fut * d).sum(-1)
        valid = np.asarray(dir_valid, dtype=bool)
        out[f"{name}_upper"] = np.where(valid, (top - ref).mean(-1), np.nan)
        out[f"{name}_lower"] = np.where(valid, (bottom - ref).mean(-1), np.nan)
    return out
