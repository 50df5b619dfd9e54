"""Index helpers for ragged data stored flat: many variable-length pieces laid end to end, given by
their start offsets and lengths (polylines of a map, edge lists of a graph). Loops over pieces in
Python cost microseconds each; these are a few array passes for all pieces at once."""

from __future__ import annotations

import numpy as np


def ragged_arange(starts: np.ndarray, counts: np.ndarray) -> np.ndarray:
    """Concatenation of ``arange(s, s + c)`` for each (start, count): the flat indices of pieces."""
    starts = np.asarray(starts, np.int64)
    counts = np.asarray(counts, np.int64)
    total = int(counts.sum())
    if total == 0:
        return np.zeros(0, np.int64)
    first = np.cumsum(counts) - counts  # where each piece begins in the output
    return np.repeat(starts - first, counts) + np.arange(total)


def offsets(counts: np.ndarray) -> np.ndarray:
    """Start offset of each piece when pieces of ``counts`` are laid end to end."""
    counts = np.asarray(counts, np.int64)
    return np.cumsum(counts) - counts
