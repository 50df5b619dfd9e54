"""How a preset's size cap picks its scenarios from a file-based split: a keyed, file-stratified draw.

A cap used to keep the first scenarios in sorted-file order, so a capped split described the first
few recordings (ApolloScape val, cap 1,000: 3 of its 13 files) rather than the split. Now:

- **Files holding many scenarios** (ApolloScape's recordings): every file is parsed, each file gets
  a share of the cap proportional to its scenario count (largest remainder, ties broken by the
  key), and the scenarios within a file are drawn without replacement by an RNG keyed on the
  dataset, split and cap (:func:`stratified_indices`).
- **One scenario per file** (Argoverse 1 and 2): the files are read in a keyed random order until
  the cap is reached (:func:`keyed_order`), so a cap of 1,000 parses about 1,000 files, not the
  whole split; a stratified draw over one-scenario files is a uniform draw of files.

Either way the kept scenarios stay in file order, the draw depends on nothing but the key (the
same subset in any process, for any seed: seeds vary the model, not the data) and a cap at least
the split's size keeps the whole split. The physical limits never see the cap
(:meth:`trajrobust.datasets.adapter.FileDataset.limits`). The synthetic world is generated, not
sampled: its sizes keep their meaning.
"""

from __future__ import annotations

import hashlib
from typing import Sequence

import numpy as np

#: part of every capped split's cache key: bump when the draw changes
SAMPLING_RULE = "stratified-by-file-1"


def sampling_key(dataset: str, split: str, cap: int) -> str:
    return f"{SAMPLING_RULE}/{dataset}/{split}/cap={int(cap)}"


def _rng(key: str) -> np.random.Generator:
    return np.random.default_rng(int.from_bytes(hashlib.sha256(key.encode()).digest()[:8], "little"))


def keyed_order(n: int, key: str) -> np.ndarray:
    """A permutation of ``range(n)`` that depends only on ``key``."""
    return _rng(key + "/order").permutation(n)


def allocate(counts: Sequence[int], cap: int, key: str) -> np.ndarray:
    """Scenarios to keep per file: ``cap`` split in proportion to ``counts`` (largest remainder).

    Each share is at most the file's count and the shares sum to ``min(cap, sum(counts))``; ties in
    the remainders are broken by a keyed random order, not by file position."""
    counts = np.asarray(counts, dtype=np.int64)
    total = int(counts.sum())
    if cap >= total:
        return counts.copy()
    exact = counts * (cap / total)
    share = np.floor(exact).astype(np.int64)
    left = cap - int(share.sum())
    if left > 0:
        tiebreak = _rng(key + "/ties").random(len(counts))
        order = np.lexsort((tiebreak, -(exact - share)))  # largest remainder first
        room = order[share[order] < counts[order]]
        share[room[:left]] += 1
    return share


def stratified_indices(counts: Sequence[int], cap: int, key: str) -> np.ndarray:
    """Sorted indices into the concatenation of the files' scenarios: ``cap`` drawn, stratified by file.

    ``counts[i]`` is file ``i``'s number of scenarios, in file order; the result keeps file order."""
    counts = np.asarray(counts, dtype=np.int64)
    share = allocate(counts, cap, key)
    rng = _rng(key + "/within")
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]]).astype(np.int64)
    picked = [start + np.sort(rng.choice(n, size=k, replace=False)) if k < n else start + np.arange(n)
              for start, n, k in zip(starts, counts, share) if k > 0]
    return np.concatenate(picked) if picked else np.zeros(0, dtype=np.int64)


def files_covered(counts: Sequence[int], indices: np.ndarray) -> int:
    """How many files the kept ``indices`` come from (for the split's report)."""
    bounds = np.cumsum(np.asarray(counts, dtype=np.int64))
    return int(len(np.unique(np.searchsorted(bounds, indices, side="right"))))
