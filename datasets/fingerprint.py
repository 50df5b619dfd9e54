"""The fingerprint of a real dataset's files: (relative name, size, content SHA-256), the same for the
same files in any folder and on any machine. Content hashes are remembered by (size, mtime) so a
rerun reads no file (``$TRAJROBUST_HASH_CACHE``, default ``~/.cache/trajrobust/sha256``; ``off``
turns the memo off).
"""

from __future__ import annotations

import hashlib
import os
from pathlib import Path
from typing import Any, Iterable

#: the version of the fingerprint's rule (part of every digest: a new rule never matches an old key)
FINGERPRINT_RULE = "content-sha256/1"


def hash_cache_dir() -> Path | None:
    """Where :func:`file_sha256` remembers a file's content hash by (path, size, mtime, inode):
    ``$TRAJROBUST_HASH_CACHE``, else ``$XDG_CACHE_HOME/trajrobust/sha256`` (``~/.cache``); ``off``
    turns the memo off (every fingerprint reads every file)."""
    env = os.environ.get("TRAJROBUST_HASH_CACHE")
    if env == "off":
        return None
    if env:
        return Path(env)
    return Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "trajrobust" / "sha256"


def file_sha256(path: Path, st: os.stat_result) -> str:
    """SHA-256 of the file's bytes, remembered under its (absolute path, size, mtime, inode): a rerun
    reads no file it has hashed, and any change to a file's size or time hashes it again."""
    memo_dir = hash_cache_dir()
    stamp = f"{path.resolve()}\0{st.st_size}\0{st.st_mtime_ns}\0{st.st_ino}".encode()
    memo = memo_dir / hashlib.sha256(stamp).hexdigest() if memo_dir is not None else None
    if memo is not None:
        try:
            known = memo.read_text().strip()
            if len(known) == 64 and all(c in "0123456789abcdef" for c in known):
                return known
        except OSError:
            pass
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    digest = h.hexdigest()
    if memo is not None:
        try:
            memo_dir.mkdir(parents=True, exist_ok=True)
            tmp = memo.with_name(f".{memo.name}.{os.getpid()}.tmp")
            tmp.write_text(digest)
            os.replace(tmp, memo)  # a memo is whole or absent; a lost one is only hashed again
        except OSError:
            pass  # a read-only home: fingerprints still work, they read the files again
    return digest


def fingerprint_files(files: Iterable[Path], base: Path) -> dict[str, Any]:
    """Digest of (relative name, size, content SHA-256) of each file: the same files give the same
    digest in any folder, on any machine and after a copy that changes their times, and any change
    to a file's bytes changes it (content hashes are remembered: :func:`file_sha256`)."""
    h = hashlib.sha256(f"{FINGERPRINT_RULE}\n".encode())
    n = 0
    for p in files:
        try:
            st = p.stat()
            h.update(f"{p.relative_to(base).as_posix()}\0{st.st_size}\0{file_sha256(p, st)}\n".encode())
        except FileNotFoundError:  # e.g. a scenario folder without its parquet: parse reports it
            h.update(f"{p.relative_to(base).as_posix()}\0missing\n".encode())
        n += 1
    return {"files": n, "sha256": h.hexdigest()}
