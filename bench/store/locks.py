"""Exclusive file locks (``flock``) on cells and models, and where their lock files live.

The kernel drops an ``flock`` when its process dies, however it dies (SIGKILL included), so a
lock file that can be locked belongs to no live process: the liveness test of
:mod:`trajrobust.store.liveness` rests on it.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import os
import socket
import time
from pathlib import Path
from typing import Any, Iterator

from trajrobust import cachepaths

# ---------------------------------------------------------------------------------------------
# Locks and heartbeats

class FileLock:
    """An exclusive ``flock`` on ``path`` (released by the kernel when the holder dies)."""

    def __init__(self, path: str | os.PathLike):
        self.path = Path(path)
        self._fd: int | None = None

    def acquire(self, blocking: bool = True, timeout: float | None = None) -> bool:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | (0 if blocking and deadline is None else fcntl.LOCK_NB))
                break
            except OSError as exc:
                if exc.errno not in (errno.EAGAIN, errno.EACCES, errno.EWOULDBLOCK):
                    os.close(fd)
                    raise
                if deadline is None or time.monotonic() >= deadline:
                    os.close(fd)
                    return False
                time.sleep(0.05)
        os.ftruncate(fd, 0)
        os.write(fd, f"{socket.gethostname()} {os.getpid()}\n".encode())
        self._fd = fd
        return True

    def release(self) -> None:
        if self._fd is not None:
            fcntl.flock(self._fd, fcntl.LOCK_UN)
            os.close(self._fd)
            self._fd = None

    def __enter__(self) -> "FileLock":
        self.acquire()
        return self

    def __exit__(self, *exc: Any) -> None:
        self.release()


def lock_is_held(path: str | os.PathLike) -> bool:
    """Whether some open file (any process, this one included) holds an ``flock`` on ``path``."""
    try:
        fd = os.open(path, os.O_RDWR)
    except FileNotFoundError:
        return False
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError as exc:
        if exc.errno in (errno.EAGAIN, errno.EACCES, errno.EWOULDBLOCK):
            return True
        raise
    else:
        fcntl.flock(fd, fcntl.LOCK_UN)
        return False
    finally:
        os.close(fd)


def cell_lock_path(cache_dir: str | os.PathLike, dataset: str, result_key: str) -> Path:
    return cachepaths.cell_lock(cache_dir, dataset, result_key)


def model_lock_path(cache_dir: str | os.PathLike, model_key: str) -> Path:
    return cachepaths.model_lock(cache_dir, model_key)


@contextlib.contextmanager
def model_lock(cache_dir: str | os.PathLike, model_key: str) -> Iterator[None]:
    """Held while a model is trained or loaded, so two workers never train the same model at once."""
    with FileLock(model_lock_path(cache_dir, model_key)):
        yield
