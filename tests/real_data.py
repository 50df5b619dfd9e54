"""Where the tests find the real ApolloScape release, checked against its SHA256SUMS.

The release is read from ``../shared/data/apolloscape`` beside the repository (or
``$TRAJROBUST_APOLLOSCAPE``), never copied into it (its licence). Tests that need it skip, saying
where it goes, when it is absent; a release whose files do not match ``SHA256SUMS`` fails them.
"""

from __future__ import annotations

import hashlib
import os
from functools import lru_cache
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
DEFAULT = REPO.parent / "shared" / "data" / "apolloscape"


@lru_cache(maxsize=1)
def _checked(root: Path) -> Path:
    sums = root / "SHA256SUMS"
    bad = []
    lines = [ln.split() for ln in sums.read_text().splitlines() if ln.strip()]
    for digest, name in lines:
        path = root / name.lstrip("*")
        if not path.exists() or hashlib.sha256(path.read_bytes()).hexdigest() != digest:
            bad.append(name)
    if bad:
        raise AssertionError(f"{root}: {len(bad)} of {len(lines)} files do not match SHA256SUMS (first: {bad[0]})")
    return root


def apolloscape_root() -> Path:
    """The checked release root, or skip with where to put it."""
    root = Path(os.environ.get("TRAJROBUST_APOLLOSCAPE", DEFAULT))
    if not (root / "SHA256SUMS").exists():
        pytest.skip(f"the ApolloScape Trajectory release is not at {root} (put prediction_train/ and SHA256SUMS "
                    f"there, or set TRAJROBUST_APOLLOSCAPE)")
    return _checked(root)
