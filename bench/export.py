"""``bench run --export DIR``: the attacked scenarios as plain numpy arrays, one file per attack.

``DIR/<attack>.npz`` holds ``scenario_id`` (strings), ``hist`` and ``adv_hist`` (N, T_hist, 2),
``fut`` (N, T_fut, 2), ``pred_benign`` and ``pred_adv`` (N, T_fut, 2, top mode), all in the
dataset's world frame in metres, ``theta`` (N) and the scalar ``dt``: enough to check the bound
(``np.linalg.norm(adv_hist - hist, axis=-1).max() <= eps``) and the effect with numpy alone.
The names match ``bench data export`` where they overlap.
"""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np

from trajrobust.io import atomic_write_bytes


def write_npz(path: Path, arrays: dict[str, np.ndarray]) -> Path:
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    atomic_write_bytes(path, buf.getvalue())
    return path


def write_exports(result, out_dir: Path) -> list[Path]:
    out_dir = Path(out_dir)
    return [write_npz(out_dir / f"{name}.npz", arrays) for name, arrays in result.exports.items()]
