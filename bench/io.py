"""Atomic file writes: a crash leaves either the old file or the new one, never half of one."""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path
from typing import Any


def _read_umask() -> int:
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


# read once, at import: os.umask can only be read by setting it, which races with other threads
_UMASK = _read_umask()


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> None:
    """Write ``data`` to ``path`` through a temporary file and a rename. The file gets the mode an
    ordinary ``open`` would give (0666 less the umask), not mkstemp's 0600, so a shared cache or a
    published results folder stays readable by the others it is meant for."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        os.fchmod(fd, 0o666 & ~_UMASK)
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def atomic_write_text(path: str | os.PathLike, text: str) -> None:
    atomic_write_bytes(path, text.encode())


def atomic_write_figure(path: str | os.PathLike, fig: Any, **savefig: Any) -> Path:
    """A matplotlib figure saved as PNG through :func:`atomic_write_bytes`: ``savefig(path)`` follows
    a symlink planted in an output folder and overwrites what it points to; a rename replaces the link."""
    import io

    buf = io.BytesIO()
    fig.savefig(buf, format="png", **savefig)
    atomic_write_bytes(path, buf.getvalue())
    return Path(path)


def atomic_write_json(path: str | os.PathLike, obj: Any) -> None:
    atomic_write_text(path, json.dumps(obj, indent=1, sort_keys=True, default=str) + "\n")


def npz_headers(path: Path, max_bytes: int) -> dict[str, tuple[tuple[int, ...], Any]]:
    """Each member's (shape, dtype) from its .npy header, checked against the bytes the zip holds,
    so a header claiming 10^12 rows is an error, not an allocation."""
    import zipfile

    import numpy as np

    out = {}
    with zipfile.ZipFile(path) as zf:
        for info in zf.infolist():
            if not info.filename.endswith(".npy"):
                raise ValueError(f"{path}: member {info.filename!r} is not a .npy array")
            with zf.open(info) as fh:
                version = np.lib.format.read_magic(fh)
                read = np.lib.format.read_array_header_1_0 if version == (1, 0) else np.lib.format.read_array_header_2_0
                shape, _, dtype = read(fh)
            nbytes = int(np.prod(shape, dtype=np.float64) * dtype.itemsize)
            if nbytes > min(info.file_size, max_bytes):
                raise ValueError(f"{path}: array {info.filename[:-4]!r} claims shape {shape} ({nbytes} bytes) but the "
                                 f"file holds {info.file_size}: truncated or forged")
            out[info.filename[:-4]] = (tuple(shape), dtype)
    return out
