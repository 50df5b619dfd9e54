"""Shared machinery of the real-dataset adapters (Argoverse 1, Argoverse 2, ApolloScape).

- :class:`DatasetFormatError`: malformed input, naming the file, the row and the problem.
- :func:`list_files` / :func:`fingerprint_files`: sorted raw files and a digest of their names,
  sizes and contents (the cache key's view of the raw input; content hashes are remembered by
  path, size and modification time, so a rerun reads no file again).
- :func:`parse_files`: runs a per-file parser over a split, in a pool of 2 processes for large
  splits (with a tqdm bar), in sorted-file order either way; malformed files either raise or, with
  ``on_error="skip"``, are listed with their reason; valid-but-unusable cases are counted by reason.
- :func:`limits_cached`: physical limits from a split's vehicle tracks, cached beside the splits.

Nothing here imports torch, so the worker processes stay light.
"""

from __future__ import annotations

import gc
import json
import multiprocessing as mp
import os
import sys
from collections import Counter
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

# A split with more files than this is parsed by a process pool (both cores of a 2-core machine).
PARALLEL_MIN_FILES = 256  # below this, starting the forkserver and its workers (about 0.7 s) costs more than it saves
WORKERS_ENV = "TRAJROBUST_DATA_WORKERS"  # number of parsing processes; 1 = serial; default 2
MAX_LISTED_SKIPS = 20  # printed summary lists this many skipped files, then counts the rest


class DatasetFormatError(ValueError):
    """Malformed raw input. ``row`` is the 1-based line number in a text file (``row_kind="line"``),
    the 1-based row of a table (``"row"``) or None when the problem is the whole file. ``kind`` is a
    short category used to group skipped files (e.g. "missing column", "unparsable number")."""

    def __init__(self, file: str | os.PathLike, row: int | None, problem: str, kind: str = "malformed",
                 row_kind: str = "line"):
        self.file, self.row, self.problem, self.kind, self.row_kind = str(file), row, problem, kind, row_kind
        where = f"{self.file}, {row_kind} {row}" if row is not None else self.file
        super().__init__(f"{where}: {problem}")

    def __reduce__(self):  # keep all fields when the error crosses a process boundary
        return (DatasetFormatError, (self.file, self.row, self.problem, self.kind, self.row_kind))

    def to_json(self) -> dict[str, Any]:
        return {"file": self.file, "row": self.row, "row_kind": self.row_kind, "kind": self.kind,
                "problem": self.problem, "message": str(self)}


# ----------------------------------------------------------------------------------------------
# Roots, files and fingerprints

def require_root(dataset: str, root: str | os.PathLike | None, layout: str) -> Path:
    """The dataset root as a Path, or a clear error saying what layout is expected."""
    if root is None:
        raise ValueError(f"dataset {dataset!r} reads real files: give its root folder (--root DIR); expected "
                         f"layout: {layout}")
    path = Path(root)
    if not path.is_dir():
        raise FileNotFoundError(f"dataset {dataset!r}: root {path} does not exist or is not a folder; "
                                f"expected layout: {layout}")
    return path


def list_files(folder: Path, pattern: str) -> list[Path]:
    """Files in ``folder`` matching the glob ``pattern``, sorted by path (the order every adapter uses).
    A match that is not a readable file (a broken link, a folder) is an error naming it, not a file
    quietly left out of the split."""
    if not folder.is_dir():
        return []
    found = sorted(folder.glob(pattern))
    broken = [p for p in found if not p.is_file()]
    if broken:
        more = f" ({len(broken) - 1} more like it)" if len(broken) > 1 else ""
        raise DatasetFormatError(broken[0], None, f"matches {pattern} but is not a readable file "
                                 f"(a broken link or a folder){more}", kind="not a file")
    return found


def row_to_line(path: Path, row_index: int, header_lines: int = 0) -> int:
    """1-based line number of data row ``row_index`` (0-based) of a text file, skipping blank lines
    as the CSV readers do. Only called when reporting an error."""
    seen = -1
    with open(path, "rb") as f:
        for lineno, line in enumerate(f, start=1):
            if lineno <= header_lines or not line.strip():
                continue
            seen += 1
            if seen == row_index:
                return lineno
    return -1


# ----------------------------------------------------------------------------------------------
# Per-file results and the parse loop

@dataclass
class FileResult:
    """What a per-file parser returns: scenarios, counts of unusable cases, limit tracks."""

    scenarios: list = field(default_factory=list)
    unusable: Counter = field(default_factory=Counter)
    tracks: list[np.ndarray] = field(default_factory=list)  # vehicle tracks for the physical limits
    dts: list[float] = field(default_factory=list)  # their time steps
    error: dict[str, Any] | None = None  # set when the file was skipped (on_error="skip")


@dataclass
class ParseOutcome:
    scenarios: list
    unusable: Counter
    skipped: list[dict[str, Any]]
    tracks: list[np.ndarray]
    dts: list[float]
    files_read: int
    files_total: int
    workers: int = 1  # parsing processes used
    per_file: list[int] = field(default_factory=list)  # scenarios each file read gave, in read order
    sampling: dict[str, Any] | None = None  # how a size cap drew the scenarios (None: uncapped)


_WORKER: dict[str, Any] = {}


@contextmanager
def gc_paused():
    """Cyclic garbage collection off for the block. Parsing a map archive allocates tens of
    thousands of small dicts and lists (none in reference cycles); each allocation burst otherwise
    sets off collections that rescan everything already parsed (about 20% of a first parse)."""
    was = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        if was:
            gc.enable()


def _worker_init(fn: Callable, ctx: Any, on_error: str, init: Callable | None) -> None:
    _WORKER.update(fn=fn, ctx=ctx, on_error=on_error)
    if init is not None:
        init(ctx)


def _run_one(path: Path) -> FileResult:
    with gc_paused():
        return _compact(_guarded(_WORKER["fn"], path, _WORKER["ctx"], _WORKER["on_error"]))


def _compact(res: FileResult, restore: bool = False) -> FileResult:
    """Shrink (or, with ``restore``, undo) the lane graphs of a worker's result, in place.

    Results cross from the workers through a pipe and the dilated edge lists are most of their
    bytes, so they travel as uint16 (int32 for graphs over 65535 nodes) and the 0/1 attributes as
    float32; on arrival they are int64 and float64 again, exactly as parsed.
    """
    for sc in res.scenarios:
        g = getattr(sc, "lanes", None)
        if g is None:
            continue
        if restore:
            it, ft = np.int64, np.float64
        else:
            it, ft = (np.uint16 if g.num_nodes <= np.iinfo(np.uint16).max else np.int32), np.float32
        g.pre = [e.astype(it) for e in g.pre]
        g.suc = [e.astype(it) for e in g.suc]
        g.left, g.right = g.left.astype(it), g.right.astype(it)
        g.turn, g.control, g.intersect = g.turn.astype(ft), g.control.astype(ft), g.intersect.astype(ft)
    return res


def parse_number(path: Path, lineno: int, column: str, cell: str) -> float:
    """A finite float from a text cell, or a DatasetFormatError naming file, line and column."""
    try:
        value = float(cell)
    except ValueError:
        raise DatasetFormatError(path, lineno, f"column {column}: unparsable number {cell!r}",
                                 kind="unparsable number") from None
    if not np.isfinite(value):
        raise DatasetFormatError(path, lineno, f"column {column} is {cell!r} (NaN or inf is not allowed)",
                                 kind="NaN or inf")
    return value


def _guarded(fn: Callable, path: Path, ctx: Any, on_error: str) -> FileResult:
    try:
        return fn(path, ctx)
    except DatasetFormatError as exc:
        if on_error != "skip":
            raise
        return FileResult(error=exc.to_json())


def num_workers() -> int:
    env = os.environ.get(WORKERS_ENV)
    if env:
        return max(1, int(env))
    return max(1, min(2, os.cpu_count() or 1))


def parse_files(fn: Callable[[Path, Any], FileResult], files: Sequence[Path], ctx: Any, *, on_error: str = "raise",
                cap: int | None = None, desc: str = "parsing", init: Callable[[Any], None] | None = None,
                workers: int | None = None, min_parallel: int | None = None) -> ParseOutcome:
    """Apply ``fn(path, ctx)`` to each file in order and gather the results.

    Large splits (more than ``min_parallel`` files, default :data:`PARALLEL_MIN_FILES`) go through a
    pool of ``workers`` processes (default 2, env ``TRAJROBUST_DATA_WORKERS``); results come back in
    file order, so the outcome is identical to the serial loop. ``cap`` stops after that many
    scenarios (the first ones in the order of ``files``; the adapters pass a keyed order,
    :mod:`trajrobust.datasets.sampling`). ``init(ctx)`` runs once per process before parsing
    (e.g. loading a city map). A :class:`DatasetFormatError` propagates unless ``on_error="skip"``.
    """
    if on_error not in ("raise", "skip"):
        raise ValueError(f"on_error must be 'raise' or 'skip', not {on_error!r}")
    from tqdm.auto import tqdm

    from trajrobust.datasets.base import progress_off

    workers = num_workers() if workers is None else max(1, workers)
    min_parallel = PARALLEL_MIN_FILES if min_parallel is None else min_parallel
    out = ParseOutcome([], Counter(), [], [], [], 0, len(files))
    bar = None

    def take(res: FileResult) -> bool:
        out.files_read += 1
        out.per_file.append(len(res.scenarios))
        bar.update(1)
        if res.error is not None:
            out.skipped.append(res.error)
        out.scenarios.extend(res.scenarios)
        out.unusable.update(res.unusable)
        out.tracks.extend(res.tracks)
        out.dts.extend(res.dts)
        return cap is not None and len(out.scenarios) >= cap

    if init is not None:  # in this process first, so errors surface here (workers run it again)
        init(ctx)
    try:
        if workers > 1 and len(files) > min_parallel:
            out.workers = workers
            # forkserver, not fork: a parent that has run torch holds OpenMP threads, and a forked
            # child of such a process can crash or hang (multiprocessing.Pool then waits forever);
            # ProcessPoolExecutor turns a dead worker into BrokenProcessPool instead of a hang
            from concurrent.futures import ProcessPoolExecutor

            method = "forkserver" if "forkserver" in mp.get_all_start_methods() else "spawn"
            mp_context = mp.get_context(method)
            if method == "forkserver":  # the server imports the parser once; workers fork with it loaded
                mp_context.set_forkserver_preload([fn.__module__])
            with ProcessPoolExecutor(workers, mp_context=mp_context, initializer=_worker_init,
                                     initargs=(fn, ctx, on_error, init)) as pool:
                bar = tqdm(total=len(files), desc=desc, unit="file", disable=True if progress_off() else None, leave=False)
                chunk = max(1, min(16, len(files) // (workers * 8)))
                for res in pool.map(_run_one, files, chunksize=chunk):
                    if take(_compact(res, restore=True)):
                        pool.shutdown(wait=True, cancel_futures=True)
                        break
        else:
            bar = tqdm(total=len(files), desc=desc, unit="file", disable=True if progress_off() else None, leave=False)
            with gc_paused():
                for path in files:
                    if take(_guarded(fn, path, ctx, on_error)):
                        break
    finally:
        if bar is not None:
            bar.close()
    if cap is not None:
        del out.scenarios[cap:]
    return out


def report_of(outcome: ParseOutcome, **extra: Any) -> dict[str, Any]:
    """The ``ScenarioSet.report`` of a parsed split (JSON-able)."""
    by_kind = Counter(s["kind"] for s in outcome.skipped)
    return {"files_total": outcome.files_total, "files_read": outcome.files_read, "workers": outcome.workers,
            "scenarios": len(outcome.scenarios), "skipped_files": outcome.skipped,
            "skipped_by_kind": dict(sorted(by_kind.items())), "unusable": dict(sorted(outcome.unusable.items())),
            **({"sampling": outcome.sampling} if outcome.sampling else {}), **extra}


def split_headline(report: dict[str, Any]) -> str:
    """``1000 scenarios from 13 of 13 files (cap 1000, drawn by file), CV ADE 2.61 m``."""
    sampling = report.get("sampling")
    files = (f"{sampling['files_with_scenarios']} of {report.get('files_total', 0)} files (cap {sampling['cap']}, "
             f"drawn by file)" if sampling else f"{report.get('files_read', 0)} files")
    cv = report.get("cv_ade_m")
    return f"{report.get('scenarios', 0)} scenarios from {files}" + (f", CV ADE {cv:.2f} m" if cv is not None else "")


def print_summary(dataset: str, split: str, report: dict[str, Any], stream=None) -> None:
    """The summary printed at the end of a parse: skipped files with reasons, unusable counts."""
    stream = stream or sys.stderr
    skipped, unusable = report.get("skipped_files", []), report.get("unusable", {})
    if not skipped and not unusable:
        return
    lines = [f"{dataset} {split}: {split_headline(report)}"]
    if skipped:
        lines.append(f"  skipped {len(skipped)} malformed file(s):")
        lines += [f"    {s['message']}" for s in skipped[:MAX_LISTED_SKIPS]]
        if len(skipped) > MAX_LISTED_SKIPS:
            lines.append(f"    ... and {len(skipped) - MAX_LISTED_SKIPS} more (see the split's report)")
    for reason, count in sorted(unusable.items()):
        lines.append(f"  unusable: {count} x {reason}")
    print("\n".join(lines), file=stream)


# ----------------------------------------------------------------------------------------------
# Physical limits, cached beside the splits

def limits_cached(cache_dir: Path, dataset: str, key: dict[str, Any], compute: Callable[[], Any]):
    """``compute()`` (a :class:`PhysicalLimits`) cached as JSON under ``cache_dir`` by ``key``.

    Building a validation split needs the training split's limits; caching them by the training
    files' fingerprint avoids re-reading the training split for every other split.
    """
    from trajrobust.cachepaths import limits_file
    from trajrobust.datasets.limits import PhysicalLimits
    from trajrobust.hashing import stable_hash
    from trajrobust.io import atomic_write_json

    path = limits_file(cache_dir, dataset, stable_hash(key))
    if path.exists():
        return PhysicalLimits.from_json(json.loads(path.read_text()))
    limits = compute()
    atomic_write_json(path, limits.to_json())
    return limits
