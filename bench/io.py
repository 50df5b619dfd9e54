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


# renameat2(2)'s flag that swaps two paths in one step (Linux >= 3.15; glibc >= 2.28 exports it)
_RENAME_EXCHANGE = 2
_AT_FDCWD = -100


def _exchange(a: Path, b: Path) -> bool:
    """Swap the folders ``a`` and ``b`` atomically; False where the system cannot (then nothing moved)."""
    import ctypes
    import errno

    try:
        libc = ctypes.CDLL(None, use_errno=True)
        renameat2 = libc.renameat2
    except (OSError, AttributeError):
        return False
    if renameat2(_AT_FDCWD, os.fsencode(a), _AT_FDCWD, os.fsencode(b), _RENAME_EXCHANGE) == 0:
        return True
    err = ctypes.get_errno()
    if err in (errno.ENOSYS, errno.EINVAL, errno.ENOTSUP):  # a kernel or filesystem without the flag
        return False
    raise OSError(err, f"swapping {a} and {b}: {os.strerror(err)}")


def _previous(target: Path) -> Path:
    return target.with_name(f".{target.name}.previous")


def recover_dir(target: str | os.PathLike) -> None:
    """Undo a swap that :func:`replace_dir`'s two-rename fallback left half done (killed between its
    renames): the previous folder comes back. A no-op where the swap was atomic."""
    target = Path(target)
    prev = _previous(target)
    if prev.is_dir() and not target.exists():
        os.rename(prev, target)
    elif prev.is_dir():
        import shutil

        shutil.rmtree(prev)  # the swap finished; only its clean-up was cut short


def replace_dir(staged: str | os.PathLike, target: str | os.PathLike) -> None:
    """Make the folder ``staged`` the folder ``target`` in one step, removing the old one: a reader or
    a kill sees the whole old folder or the whole new one. Both must be on one filesystem."""
    import shutil

    staged, target = Path(staged), Path(target)
    if not target.exists():
        os.rename(staged, target)
    elif target.is_symlink() or not target.is_dir():
        raise ValueError(f"{target}: not a folder (a file or a symlink); refusing to replace it")
    elif _exchange(staged, target):
        shutil.rmtree(staged)  # now the old folder
    else:  # not atomic between the renames; recover_dir undoes a kill there
        os.rename(target, _previous(target))
        os.rename(staged, target)
        shutil.rmtree(_previous(target))


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _walk(folder: Path) -> list[Path]:
    """Every entry below ``folder``, not descending into symlinked folders (``rglob`` does)."""
    out = []
    for dirpath, dirnames, filenames in os.walk(folder, followlinks=False):
        base = Path(dirpath)
        out += [base / d for d in dirnames] + [base / f for f in filenames]
    return out


def staging_dir(target: str | os.PathLike, keep: Any = None) -> Path:
    """A new folder beside ``target`` for writing its next version: it starts with the files of
    ``target`` (hard links where possible) whose path relative to ``target`` passes ``keep``
    (default: none); a symlink anywhere in ``target`` is an error naming it. Staging folders that a
    killed writer left are removed first. Finish with :func:`replace_dir`, or remove it on error."""
    import shutil

    target = Path(target)
    target.parent.mkdir(parents=True, exist_ok=True)
    recover_dir(target)
    for old in target.parent.glob(f".{target.name}.staging-*"):
        pid = old.name.rsplit("-", 2)[-2]
        if old.is_dir() and pid.isdigit() and not _alive(int(pid)):
            shutil.rmtree(old, ignore_errors=True)
    staged = Path(tempfile.mkdtemp(dir=target.parent, prefix=f".{target.name}.staging-{os.getpid()}-"))
    os.chmod(staged, 0o777 & ~_UMASK)
    if keep is not None and target.is_dir():
        for src in sorted(_walk(target)):
            rel = src.relative_to(target)
            if src.is_symlink():  # a writer would follow it out of the folder; never copied, never followed
                shutil.rmtree(staged, ignore_errors=True)
                raise ValueError(f"{src}: a symlink in the output folder {target}; the writers never follow "
                                 "one (it could point outside): remove it, or choose another folder")
            if src.is_dir() or not keep(rel.as_posix()):
                continue
            dst = staged / rel
            dst.parent.mkdir(parents=True, exist_ok=True)
            try:
                os.link(src, dst)  # the writers replace files by rename, so a shared inode is never changed
            except OSError:
                shutil.copy2(src, dst)
    return staged


class staged_output:
    """``with staged_output(target, keep) as folder:`` write into ``folder``; on success it replaces
    ``target`` whole (:func:`replace_dir`), on an exception it is removed and ``target`` is untouched."""

    def __init__(self, target: str | os.PathLike, keep: Any = None) -> None:
        self.target, self.keep = Path(target), keep

    def __enter__(self) -> Path:
        self.folder = staging_dir(self.target, self.keep)
        return self.folder

    def __exit__(self, exc_type: Any, exc: Any, tb: Any) -> None:
        import shutil

        if exc_type is None:
            replace_dir(self.folder, self.target)
        else:
            shutil.rmtree(self.folder, ignore_errors=True)
