"""Checks the adapters run on raw values, each raising :class:`DatasetFormatError` that names the file,
the line or record, and what is wrong: numbers that are not finite, text that is not UTF-8,
implausible coordinates and speeds, duplicated keys.
"""

from __future__ import annotations

from pathlib import Path
from typing import Callable

import numpy as np

from trajrobust.datasets.raw import DatasetFormatError


def finite_or_error(values: np.ndarray, path: Path, column: str, row_of: Callable[[int], int | None],
                    row_kind: str = "line") -> None:
    """Raise a DatasetFormatError at the first NaN or inf in ``values``."""
    bad = ~np.isfinite(values)
    if bad.any():
        i = int(np.argmax(bad))
        raise DatasetFormatError(path, row_of(i),
                                 f"column {column} is {float(values[i])!r} (NaN or inf is not allowed)",
                                 kind="NaN or inf", row_kind=row_kind)


def text_or_error(path: Path, data: bytes, what: str) -> None:
    """Raise a DatasetFormatError for an empty file or one that is not text (a NUL byte or invalid
    UTF-8 in its first 64 KiB), saying so instead of quoting its bytes as a header."""
    if not data:
        raise DatasetFormatError(path, None, f"empty file (0 bytes), expected {what}", kind="empty file")
    head = data[:65536]
    nul = head.find(b"\x00")
    try:
        head.decode("utf-8-sig")
        bad = nul
    except UnicodeDecodeError as exc:
        bad = exc.start if nul < 0 else min(nul, exc.start)
        if len(head) == 65536 and exc.start >= len(head) - 3:  # a character cut by the 64 KiB window
            bad = nul
    if bad >= 0:
        raise DatasetFormatError(path, None, f"binary content at byte {bad}: not {what}", kind="not text")


#: plausibility bounds of raw positions (ours): beyond them a value is corrupt, not a vehicle. City
#: frames and UTM stay well inside 1e7 m; 1000 m/s between consecutive samples of one track is far
#: above any tracker glitch (an identity swap jumps tens of metres) and below a corrupt jump of km.
MAX_COORD_M = 1e7
MAX_SPEED_MPS = 1000.0


def plausible_or_error(xy: np.ndarray, track: np.ndarray, time_s: np.ndarray, path: Path,
                       row_of: Callable[[int], int | None], row_kind: str = "line") -> None:
    """Raise a DatasetFormatError at the first position beyond :data:`MAX_COORD_M` or the first
    sample that moves its track faster than :data:`MAX_SPEED_MPS` from its previous sample (rows
    in any order; ``time_s`` the sample times). Such values would make the physical limits, and so
    the attack's budget, absurd or infinite."""
    if not len(xy):
        return
    far = np.abs(xy).max(axis=1) > MAX_COORD_M
    if far.any():
        i = int(np.argmax(far))
        raise DatasetFormatError(path, row_of(i), f"position ({xy[i, 0]:.6g}, {xy[i, 1]:.6g}) is implausible "
                                 f"(|x|, |y| at most {MAX_COORD_M:g} m)", kind="implausible value", row_kind=row_kind)
    order = np.lexsort((time_s, track))
    same = track[order][1:] == track[order][:-1]
    dt = np.diff(time_s[order])
    dist = np.linalg.norm(np.diff(xy[order], axis=0), axis=1)
    fast = same & (dt > 0) & (dist > MAX_SPEED_MPS * dt)
    if fast.any():
        k = int(np.argmax(fast))
        i, prev = int(order[k + 1]), int(order[k])
        raise DatasetFormatError(path, row_of(i), f"the track moves {dist[k]:.4g} m in {dt[k]:.3g} s from "
                                 f"{row_kind} {row_of(prev)} (over {MAX_SPEED_MPS:g} m/s: corrupt data)",
                                 kind="implausible value", row_kind=row_kind)


def first_duplicate(keys: np.ndarray) -> tuple[int, int] | None:
    """Indices (first, second) of the first repeated key in ``keys`` (by position of the repeat)."""
    order = np.argsort(keys, kind="stable")
    sk = keys[order]
    dup = np.nonzero(sk[1:] == sk[:-1])[0]
    if dup.size == 0:
        return None
    # among all repeats, report the one whose second occurrence comes first in the file
    seconds = order[dup + 1]
    j = int(np.argmin(seconds))
    return int(order[dup[j]]), int(seconds[j])
