"""Physical limits of vehicle motion, per dataset (docs/METHOD.md §3; docs/THREAT_MODEL.md, "Physical limits").

Where a dataset adapter declares published reference limits (``Dataset.reference_limits``:
ApolloScape declares Zhang et al.'s five constants, exactly), those are the limits. Every other
dataset computes them from its whole training split's vehicle tracks (history + future) with one
rule: the :data:`DEFAULT_PERCENTILE` th percentile of each per-frame finite-difference quantity,
in SI units with each track's own time step. The percentile is the one that, applied to
ApolloScape's training files, lands closest to Zhang's constants (``scripts/limits_calibration.py``).
The maximum (Zhang's ``get_physical_constraints``) stays as an option. The same finite-difference
rule is used by the attack's feasibility check (``trajrobust.attacks.feasibility``), so both live
on :func:`motion_profile`.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

LIMIT_NAMES = ("speed", "lon_acc", "lat_acc", "lon_jerk", "lat_jerk")
#: Zhang et al.'s names of the same quantities (``get_metrics``), per time step, step^2, step^3
ZHANG_NAMES = ("scalar_v", "linear_a", "rotate_a", "linear_aa", "rotate_aa")
#: The per-frame percentile of the computed rule: over ApolloScape's training split (32 files,
#: 14-16 k frames per quantity) p98.7 puts every quantity within 0.81x-1.23x of Zhang's constant,
#: the smallest largest deviation of the 0.1-steps from p97 to p99.5 (docs/THREAT_MODEL.md, "Physical limits")
DEFAULT_PERCENTILE = 98.7
#: ``Preset.limits`` values: "reference" (a dataset's published limits where it declares them,
#: else the percentile rule), "p<N>" (the N-th percentile, computed, even where a reference
#: exists), "max" (the maximum, computed)
LIMIT_RULE_HELP = "reference | p<percentile> (e.g. p99) | max"


@dataclass(frozen=True)
class PhysicalLimits:
    """Maxima of speed (m/s), |longitudinal/lateral acceleration| (m/s^2) and jerk (m/s^3)."""

    speed: float
    lon_acc: float
    lat_acc: float
    lon_jerk: float
    lat_jerk: float
    source: str = ""  # how they were computed, e.g. "max over 4000 train tracks"

    def __post_init__(self) -> None:
        bad = {k: getattr(self, k) for k in LIMIT_NAMES if not np.isfinite(float(getattr(self, k)))}
        if bad:  # an infinite limit makes every perturbation feasible: the threat model is gone
            raise ValueError(f"physical limits ({self.source or 'no source'}) must be finite; got "
                             + ", ".join(f"{k}={v!r}" for k, v in bad.items()))

    def as_dict(self) -> dict[str, float]:
        return {k: float(getattr(self, k)) for k in LIMIT_NAMES}

    def to_json(self) -> dict:
        return asdict(self)

    @classmethod
    def from_json(cls, d: dict) -> "PhysicalLimits":
        return cls(**{k: float(d[k]) for k in LIMIT_NAMES}, source=str(d.get("source", "")))

    def as_array(self) -> np.ndarray:
        return np.array([getattr(self, k) for k in LIMIT_NAMES], np.float64)

    @classmethod
    def from_per_step(cls, per_step: dict[str, float], dt: float, source: str) -> "PhysicalLimits":
        """Limits given as Zhang's code gives them (metres per step, step^2, step^3 under his names,
        :data:`ZHANG_NAMES`), converted exactly to SI units for a time step of ``dt`` seconds."""
        missing = [k for k in ZHANG_NAMES if k not in per_step]
        if missing:
            raise ValueError(f"per-step limits ({source}) lack {', '.join(missing)}")
        power = (1, 2, 2, 3, 3)
        return cls(**{k: float(per_step[z]) / float(dt) ** p for k, z, p in zip(LIMIT_NAMES, ZHANG_NAMES, power)},
                   source=source)


def parse_limits_rule(rule: str) -> tuple[bool, float | None]:
    """``Preset.limits`` -> (use a dataset's reference limits where declared, percentile or None
    for the maximum). Raises ValueError naming the valid forms."""
    text = str(rule).strip()
    if text == "reference":
        return True, DEFAULT_PERCENTILE
    if text == "max":
        return False, None
    if text.startswith("p"):
        try:
            pct = float(text[1:])
        except ValueError:
            pct = float("nan")
        if 0 < pct <= 100:
            return False, pct
    raise ValueError(f"limits rule {rule!r} is not one of: {LIMIT_RULE_HELP} (a percentile in (0, 100])")


def motion_profile(xy: np.ndarray, dt: float | np.ndarray) -> dict[str, np.ndarray]:
    """Finite-difference magnitudes of a track (..., T, 2), as Zhang's ``get_metrics``.

    v = diff(x)/dt, a = diff(v)/dt, j = diff(a)/dt; u = v/|v|, right normal r = (u_y, -u_x);
    lon_acc[i] = |u[i].a[i]|, lat_acc[i] = |r[i].a[i]|, lon_jerk[i] = |u[i].j[i]|,
    lat_jerk[i] = |r[i].j[i]| (i indexes the first of the differenced frames).
    ``dt`` is a scalar or broadcastable to (..., 1) (one step per track).
    """
    dt = np.asarray(dt, np.float64)
    if dt.ndim:
        dt = dt[..., None, None]
    v = np.diff(xy, axis=-2) / dt
    a = np.diff(v, axis=-2) / dt
    j = np.diff(a, axis=-2) / dt
    speed = np.linalg.norm(v, axis=-1)
    u = v / np.maximum(speed, 1e-9)[..., None]
    r = np.stack([u[..., 1], -u[..., 0]], axis=-1)
    ua, ra = u[..., : a.shape[-2], :], r[..., : a.shape[-2], :]
    uj, rj = u[..., : j.shape[-2], :], r[..., : j.shape[-2], :]
    return {
        "speed": speed,
        "lon_acc": np.abs((ua * a).sum(-1)),
        "lat_acc": np.abs((ra * a).sum(-1)),
        "lon_jerk": np.abs((uj * j).sum(-1)),
        "lat_jerk": np.abs((rj * j).sum(-1)),
    }


def trace_over_limits(xy: np.ndarray, dt: float, limits: PhysicalLimits) -> bool:
    """Whether a trace (T, 2) breaks one of ``limits`` anywhere (float64, the rule of
    :func:`motion_profile`); a trace of fewer than 2 frames breaks nothing."""
    prof = motion_profile(np.asarray(xy, np.float64), float(dt))
    return any(bool((prof[k] > getattr(limits, k)).any()) for k in LIMIT_NAMES)


def limits_from_tracks(tracks: list[np.ndarray], dts: list[float] | np.ndarray, *, percentile: float | None = None,
                       source: str = "") -> PhysicalLimits:
    """Limits over vehicle tracks: the maximum (default) or a percentile of each quantity.

    ``tracks`` are (T_i, 2) arrays of consecutive positions, ``dts`` their time steps (a track
    with varying steps should be passed as pieces of constant step, or resampled).
    """
    if not tracks:
        raise ValueError("cannot compute physical limits from zero tracks")
    values: dict[str, list[np.ndarray]] = {k: [] for k in LIMIT_NAMES}
    kept = [(np.asarray(xy, np.float64), float(dt)) for xy, dt in zip(tracks, dts) if len(xy) >= 4]
    if not kept:
        raise ValueError("cannot compute physical limits: no track has the 4 frames jerk needs")
    for dt in sorted({dt for _, dt in kept}):  # tracks of one time step share one profile call
        group = [xy for xy, d in kept if d == dt]
        for k, v in _profile_of_concatenated(group, dt).items():
            values[k].append(v)
    agg = (lambda x: float(np.max(x))) if percentile is None else (lambda x: float(np.percentile(x, percentile)))
    how = "max" if percentile is None else f"p{percentile:g}"
    src = source or f"{how} over {len(kept)} tracks"
    return PhysicalLimits(**{k: agg(np.concatenate(values[k])) for k in LIMIT_NAMES}, source=src)


# finite differences each quantity spans: speed needs 2 consecutive frames, acceleration 3, jerk 4
_FRAMES = {"speed": 2, "lon_acc": 3, "lat_acc": 3, "lon_jerk": 4, "lat_jerk": 4}


def _profile_of_concatenated(tracks: list[np.ndarray], dt: float) -> dict[str, np.ndarray]:
    """:func:`motion_profile` values of every track, from one call over the tracks laid end to end
    (thousands of short tracks: one call instead of one each); the differences that straddle two
    tracks are dropped. Same values as per-track calls, in the same order."""
    lens = np.array([len(t) for t in tracks], np.int64)
    prof = motion_profile(np.concatenate(tracks, axis=0), dt)
    # frames left in its own track from each point on (itself included)
    left = np.repeat(np.cumsum(lens), lens) - np.arange(int(lens.sum()))
    return {k: v[left[:len(v)] >= _FRAMES[k]] for k, v in prof.items()}
