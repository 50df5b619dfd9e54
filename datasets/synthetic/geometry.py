"""Plane-curve helpers for the synthetic road network (metres, radians, numpy only).

Roads are built from a reference curve integrated from a curvature profile (so curves have
clothoid-like transitions rather than kinks) and lanes are parallel offsets of it; connectors
inside intersections and ramps are cubic Hermite curves between two posed points.
"""

from __future__ import annotations

import numpy as np


def unit(theta: np.ndarray | float) -> np.ndarray:
    """Unit vector(s) (..., 2) at angle(s) ``theta``."""
    theta = np.asarray(theta, np.float64)
    return np.stack([np.cos(theta), np.sin(theta)], axis=-1)


def left_normal(tangent: np.ndarray) -> np.ndarray:
    """Rotate unit tangents (..., 2) by +90 degrees."""
    return np.stack([-tangent[..., 1], tangent[..., 0]], axis=-1)


def wrap_angle(a: np.ndarray | float) -> np.ndarray:
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


def arc_length(pts: np.ndarray) -> np.ndarray:
    """Cumulative arc length (P,) of a polyline (P, 2), starting at 0."""
    seg = np.hypot(*np.diff(pts, axis=0).T)
    return np.concatenate([[0.0], np.cumsum(seg)])


def resample(pts: np.ndarray, step: float) -> np.ndarray:
    """Polyline resampled at equal arc-length spacing as close to ``step`` as fits (>= 2 points)."""
    cum = arc_length(pts)
    n = max(2, int(round(cum[-1] / step)) + 1)
    targets = np.linspace(0.0, cum[-1], n)
    return np.stack([np.interp(targets, cum, pts[:, 0]), np.interp(targets, cum, pts[:, 1])], axis=1)


def tangents(pts: np.ndarray) -> np.ndarray:
    """Unit tangents (P, 2) by central differences (one-sided at the ends)."""
    d = np.empty_like(pts)
    d[1:-1] = pts[2:] - pts[:-2]
    d[0], d[-1] = pts[1] - pts[0], pts[-1] - pts[-2]
    return d / np.maximum(np.hypot(d[:, 0], d[:, 1]), 1e-12)[:, None]


def curvature(pts: np.ndarray) -> np.ndarray:
    """Signed curvature (P,) (positive = turning left): turning angle per metre at each vertex."""
    out = np.zeros(len(pts))
    if len(pts) < 3:
        return out
    d = np.diff(pts, axis=0)
    seg = np.hypot(d[:, 0], d[:, 1])
    turn = wrap_angle(np.diff(np.arctan2(d[:, 1], d[:, 0])))
    out[1:-1] = turn / np.maximum(0.5 * (seg[1:] + seg[:-1]), 1e-9)
    out[0], out[-1] = out[1], out[-2]
    return out


def integrate_curvature(kappa: np.ndarray, ds: float, origin: np.ndarray, theta0: float) -> tuple[np.ndarray, np.ndarray]:
    """Reference curve from a curvature profile sampled every ``ds`` m: points (P, 2), headings (P,)."""
    # trapezoidal heading, midpoint-heading positions: exact for arcs up to O(ds^3)
    theta = theta0 + np.concatenate([[0.0], np.cumsum(0.5 * (kappa[1:] + kappa[:-1]) * ds)])
    mid = 0.5 * (theta[1:] + theta[:-1])
    steps = unit(mid) * ds
    pts = origin[None, :] + np.concatenate([np.zeros((1, 2)), np.cumsum(steps, axis=0)])
    return pts, theta


def hermite(p0: np.ndarray, h0: float, p1: np.ndarray, h1: float, step: float = 0.25) -> np.ndarray:
    """Cubic curve from pose (p0, h0) to pose (p1, h1), finely sampled.

    Where the two tangent lines meet ahead of p0 and behind p1 (a turn), each Bezier handle is the
    distance to that corner times the circular-arc factor (4/3) tan(phi/4) / tan(phi/2) (phi = the
    heading change): a circular arc for a symmetric turn, and a smooth curve with its curvature
    spread out when one leg is longer. Otherwise (straight on, lane shifts) handles are chord / 3.
    """
    u0, u1 = unit(h0), unit(h1)
    chord = float(np.hypot(*(p1 - p0)))
    phi = abs(float(wrap_angle(h1 - h0)))
    a_len = b_len = chord / 3
    det = u0[0] * (-u1[1]) - u0[1] * (-u1[0])
    if phi > 0.2 and abs(det) > 1e-6:
        # p0 + a u0 = p1 - b u1  ->  [u0, u1] [a, b]^T = p1 - p0
        a, b = np.linalg.solve(np.array([[u0[0], u1[0]], [u0[1], u1[1]]]), p1 - p0)
        if a > 0 and b > 0:
            k = (4.0 / 3.0) * np.tan(phi / 4) / np.tan(phi / 2)
            # bounded, so a nearly straight connector does not put its whole bend at one end
            a_len, b_len = np.clip(k * a, 0.2 * chord, 0.5 * chord), np.clip(k * b, 0.2 * chord, 0.5 * chord)
    c0, c1 = p0 + a_len * u0, p1 - b_len * u1
    n = max(8, int(np.ceil(chord * 1.6 / step)))
    t = np.linspace(0.0, 1.0, n)[:, None]
    return ((1 - t) ** 3) * p0 + 3 * ((1 - t) ** 2) * t * c0 + 3 * (1 - t) * t ** 2 * c1 + t ** 3 * p1


def self_clearance_ok(pts: np.ndarray, min_arc_m: float = 60.0, min_gap_m: float = 30.0) -> bool:
    """False if two points more than ``min_arc_m`` apart along the curve are closer than ``min_gap_m``."""
    cum = arc_length(pts)
    idx = np.searchsorted(cum, np.arange(0.0, cum[-1], 10.0))
    p, c = pts[idx], cum[idx]
    d = np.hypot(p[:, None, 0] - p[None, :, 0], p[:, None, 1] - p[None, :, 1])
    far = np.abs(c[:, None] - c[None, :]) > min_arc_m
    return bool(not np.any(far & (d < min_gap_m)))
