"""Semantic labels, one rule for every dataset (docs/METHOD.md §5, "Semantic labels").

Lateral intent, from the ground-truth future relative to the heading at the last observed frame:
``left``/``right`` when the end point is more than 1.5 m to that side or the heading turns by more
than 30 degrees; ``forward`` when both stay under 0.5 m and 5 degrees; otherwise no label.

Time headway, when a vehicle is ahead in the same lane (within 1.75 m laterally, 60 m ahead) at
the last observed frame and the target moves faster than 1 m/s: gap / speed, kept if in (0, 10] s;
otherwise no label. "Ahead in the same lane" is read in the target's heading frame (ours).
"""

from __future__ import annotations

import numpy as np

from trajrobust.datasets.scenario import LAT_FORWARD, LAT_LEFT, LAT_NONE, LAT_RIGHT, frame_heading

TURN_OFFSET_M, TURN_ANGLE_DEG = 1.5, 30.0
FORWARD_OFFSET_M, FORWARD_ANGLE_DEG = 0.5, 5.0
HEADWAY_LATERAL_M, HEADWAY_AHEAD_M, HEADWAY_MIN_SPEED, HEADWAY_MAX_S = 1.75, 60.0, 1.0, 10.0


def _wrap(a: float) -> float:
    return float((a + np.pi) % (2 * np.pi) - np.pi)


def final_heading(fut_xy: np.ndarray, min_disp_m: float = 0.5) -> float | None:
    """Heading at the end of the future from its last (up to) 5 frames; None if it barely moves."""
    span = fut_xy[-1] - fut_xy[max(0, len(fut_xy) - 5)]
    if np.hypot(*span) < min_disp_m:
        return None
    return float(np.arctan2(span[1], span[0]))


def lateral_label(hist_xy: np.ndarray, fut_xy: np.ndarray, heading_rad: float = float("nan")) -> int:
    """0 forward, 1 left, 2 right or -1 (no label) for one target; arrays are (T, 2) world frame."""
    if not np.isfinite(fut_xy).all():
        return LAT_NONE
    h0 = frame_heading(hist_xy, heading_rad)
    c, s = np.cos(h0), np.sin(h0)
    rel = fut_xy[-1] - hist_xy[-1]
    lat_left = -s * rel[0] + c * rel[1]  # positive = left of the heading
    h1 = final_heading(fut_xy)
    turn = 0.0 if h1 is None else np.degrees(_wrap(h1 - h0))  # positive = turned left
    if lat_left > TURN_OFFSET_M or turn > TURN_ANGLE_DEG:
        if lat_left < -TURN_OFFSET_M or turn < -TURN_ANGLE_DEG:
            return LAT_NONE  # contradictory evidence: leave unlabelled
        return LAT_LEFT
    if lat_left < -TURN_OFFSET_M or turn < -TURN_ANGLE_DEG:
        return LAT_RIGHT
    if abs(lat_left) < FORWARD_OFFSET_M and abs(turn) < FORWARD_ANGLE_DEG:
        return LAT_FORWARD
    return LAT_NONE


def headway_label(hist_xy: np.ndarray, dt_s: float, nbr_last_xy: np.ndarray, nbr_last_valid: np.ndarray,
                  heading_rad: float = float("nan")) -> float:
    """Time headway (s) to the nearest vehicle ahead in the same lane, or NaN.

    ``nbr_last_xy`` (N, 2) are the neighbours' positions at the last observed frame, valid where
    ``nbr_last_valid`` (N,). Speed is the last observed displacement over ``dt_s``.
    """
    speed = float(np.hypot(*(hist_xy[-1] - hist_xy[-2]))) / dt_s
    if speed <= HEADWAY_MIN_SPEED or not np.any(nbr_last_valid):
        return float("nan")
    h0 = frame_heading(hist_xy, heading_rad)
    c, s = np.cos(h0), np.sin(h0)
    rel = nbr_last_xy[nbr_last_valid] - hist_xy[-1]
    ahead = c * rel[:, 0] + s * rel[:, 1]
    side = -s * rel[:, 0] + c * rel[:, 1]
    cand = (ahead > 0) & (ahead <= HEADWAY_AHEAD_M) & (np.abs(side) <= HEADWAY_LATERAL_M)
    if not cand.any():
        return float("nan")
    gap = float(ahead[cand].min())
    hw = gap / speed
    return hw if 0.0 < hw <= HEADWAY_MAX_S else float("nan")
