"""ApolloScape Trajectory adapter (Ma et al., TrafficPredict, AAAI 2019; docs/DATASETS.md).

Layout: ``<root>/prediction_train/result_<n>_<m>_frame.txt``: space-separated, no header, CRLF,
ten columns ``frame_id object_id object_type position_x position_y position_z object_length
object_width object_height heading``, 2 frames per second.

Splits **(ours)**: the official release has no labelled validation or test set, so the files of
``prediction_train`` are split by file name, deterministically: the first 8 hex digits of
SHA-256(file name) as an integer, modulo 100: below 70 ``train``, below 85 ``val``, else ``test``
(:func:`split_of`). A file's split never changes when other files are added or removed.

Protocol (docs/METHOD.md §1): 6 history + 6 future frames (dt 0.5 s), sliding windows over each
file with stride ``opts.extra["window_stride"]`` (default 1 frame) **(ours)**. Targets: vehicles
(types 1 and 2) present in all 12 frames of a window; neighbours: every other object but type 5
present at the last observed frame, with validity masks over the 6 history frames. Heading from
the file. No map (``lanes=None``). Unusable tracks are counted: non-vehicles, and vehicles never
present in 12 consecutive frames.

Physical limits: Zhang et al.'s published ApolloScape constants (:data:`ZHANG_LIMITS`), declared
as the dataset's reference limits and converted exactly to SI units. With ``Preset.limits`` set
to a percentile or ``max`` they are computed instead from the training split's vehicle tracks
(types 1 and 2), each run of consecutive frames a track, 0.5 s.
"""

from __future__ import annotations

import hashlib
import io
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from trajrobust.datasets.adapter import FileDataset
from trajrobust.datasets.base import DatasetOptions, register_dataset
from trajrobust.datasets.checks import first_duplicate, plausible_or_error, text_or_error
from trajrobust.datasets.labels import headway_label, lateral_label
from trajrobust.datasets.limits import PhysicalLimits
from trajrobust.datasets.raw import DatasetFormatError, FileResult, list_files, parse_number, row_to_line
from trajrobust.datasets.scenario import Scenario

DT_S = 0.5
T_HIST, T_FUT = 6, 6
COLUMNS = ("frame_id", "object_id", "object_type", "position_x", "position_y", "position_z", "object_length",
           "object_width", "object_height", "heading")
INTEGER_COLUMNS = ("frame_id", "object_id", "object_type")
#: frames are stored densely per file (tracks x frames): a frame_id beyond this is a corrupt value,
#: not a long recording (about a minute at 2 fps is 120 frames; this is a day)
MAX_FRAME_ID = 200_000
VEHICLE_TYPES = (1, 2)  # small and big vehicles
NOT_NEIGHBOUR_TYPE = 5  # "others"
OBJECT_TYPES = (1, 2, 3, 4, 5)
SPLIT_TRAIN_BELOW, SPLIT_VAL_BELOW = 70, 85
#: Zhang et al. (CVPR 2022), AdvTrajectoryPrediction ``prediction/dataset/apolloscape.py``
#: ``self.bounds``: metres per 0.5 s step, step^2, step^3; fixed, with no per-scenario raise
ZHANG_PER_STEP = {"scalar_v": 10.539, "linear_a": 4.957, "rotate_a": 0.956, "linear_aa": 8.418, "rotate_aa": 1.577}
ZHANG_LIMITS = PhysicalLimits.from_per_step(
    ZHANG_PER_STEP, DT_S, source="reference: Zhang et al. 2022 ApolloScape constants (AdvTrajectoryPrediction "
                                 "prediction/dataset/apolloscape.py), per 0.5 s step converted to SI")


def split_of(file_name: str) -> str:
    """Our deterministic split of ``prediction_train`` files (see the module docstring)."""
    h = int(hashlib.sha256(file_name.encode()).hexdigest()[:8], 16) % 100
    return "train" if h < SPLIT_TRAIN_BELOW else "val" if h < SPLIT_VAL_BELOW else "test"


@dataclass(frozen=True)
class Context:
    root: Path
    lanes: bool
    stride: int


def _diagnose(path: Path) -> None:
    """Find the first malformed line of a file the fast reader rejected, and raise for it."""
    text = path.read_bytes().decode("utf-8", "replace")
    for lineno, line in enumerate(text.splitlines(), start=1):
        cells = line.split()
        if not cells:
            continue
        if len(cells) != len(COLUMNS):
            raise DatasetFormatError(path, lineno, f"{len(cells)} fields, expected {len(COLUMNS)} "
                                     f"({' '.join(COLUMNS)})", kind="wrong field count")
        for col, cell in zip(COLUMNS, cells):
            parse_number(path, lineno, col, cell)


def read_rows(path: Path) -> np.ndarray:
    """(R, 10) float64 rows of one file, checked (numbers, integers, types, duplicates)."""
    import pandas as pd

    data = path.read_bytes()
    if not data.strip():  # an empty file is reported as a file with no rows, not an error
        return np.zeros((0, len(COLUMNS)))
    text_or_error(path, data, "an ApolloScape trajectory text file")
    try:
        df = pd.read_csv(io.BytesIO(data), sep=r"\s+", header=None, dtype=np.float64, engine="c")
    except pd.errors.EmptyDataError:
        return np.zeros((0, len(COLUMNS)))
    except (ValueError, pd.errors.ParserError) as exc:
        _diagnose(path)
        raise DatasetFormatError(path, None, f"unreadable ({exc})", kind="unparsable") from None
    rows = df.to_numpy(np.float64)
    if rows.shape[1] != len(COLUMNS) or not np.isfinite(rows).all():
        _diagnose(path)  # names the line (too few fields read as NaN, or a NaN/inf cell)
        raise DatasetFormatError(path, None, f"{rows.shape[1]} columns or non-finite values", kind="unparsable")
    line = lambda i: row_to_line(path, i)  # noqa: E731  (only on errors)
    for j, col in enumerate(INTEGER_COLUMNS):
        bad = rows[:, j] != np.round(rows[:, j])
        if bad.any():
            i = int(np.argmax(bad))
            raise DatasetFormatError(path, line(i), f"{col} {rows[i, j]!r} is not an integer", kind="wrong type")
    bad = (rows[:, 0] < 0) | (rows[:, 0] > MAX_FRAME_ID) | ~np.isin(rows[:, 2], OBJECT_TYPES)
    if bad.any():
        i = int(np.argmax(bad))
        what = (f"frame_id {rows[i, 0]:g} is negative" if rows[i, 0] < 0 else
                f"frame_id {rows[i, 0]:g} is implausible (a file covers about a minute at 2 fps; at most "
                f"{MAX_FRAME_ID} is accepted, so the dense frame arrays stay small)" if rows[i, 0] > MAX_FRAME_ID else
                f"object_type {rows[i, 2]:g} is not one of 1-5")
        raise DatasetFormatError(path, line(i), what, kind="bad value")
    return rows


def _runs(valid: np.ndarray) -> list[tuple[int, int]]:
    edges = np.diff(np.concatenate([[0], valid.astype(np.int8), [0]]))
    return list(zip(np.nonzero(edges == 1)[0], np.nonzero(edges == -1)[0]))


def parse(path: Path, ctx: Context) -> FileResult:
    """One ApolloScape file -> its sliding-window scenarios; see the module docstring."""
    res = FileResult(unusable=Counter())
    rows = read_rows(path)
    if not len(rows):
        res.unusable["file with no rows"] += 1
        return res
    frame = rows[:, 0].astype(np.int64)
    obj_ids, track = np.unique(rows[:, 1].astype(np.int64), return_inverse=True)
    plausible_or_error(rows[:, 3:5], track, frame * DT_S, path, lambda i: row_to_line(path, i))
    n_tr, n_f = len(obj_ids), int(frame.max()) + 1
    dup = first_duplicate(track * n_f + frame)
    if dup is not None:
        raise DatasetFormatError(path, row_to_line(path, dup[1]), f"duplicate (frame_id {frame[dup[1]]}, object_id "
                                 f"{obj_ids[track[dup[1]]]}), first at line {row_to_line(path, dup[0])}",
                                 kind="duplicate")
    pos = np.full((n_tr, n_f, 2), np.nan)
    pos[track, frame] = rows[:, 3:5]
    otype = np.zeros((n_tr, n_f), np.int64)  # 0 = absent
    otype[track, frame] = rows[:, 2].astype(np.int64)
    heading = np.full((n_tr, n_f), np.nan)
    heading[track, frame] = rows[:, 9]
    present = otype > 0
    vehicle = np.isin(otype, VEHICLE_TYPES)

    for k in range(n_tr):  # limit tracks: runs of consecutive vehicle frames
        for a, b in _runs(vehicle[k]):
            if b - a >= 4:
                res.tracks.append(pos[k, a:b].copy())
                res.dts.append(DT_S)
    win = T_HIST + T_FUT
    n_win = max(0, n_f - win + 1)
    cs = np.concatenate([np.zeros((n_tr, 1), np.int64), np.cumsum(present, axis=1)], axis=1)
    full = (cs[:, win:win + n_win] - cs[:, :n_win]) == win if n_win else np.zeros((n_tr, 0), bool)
    starts = np.arange(0, n_win, ctx.stride)
    last = starts + T_HIST - 1
    is_target = full[:, starts] & vehicle[:, last]  # (tracks, windows)
    # unusable tracks, counted once per track
    ever_vehicle = vehicle.any(axis=1)
    first_type = otype[np.arange(n_tr), np.argmax(present, axis=1)]
    for t in np.unique(first_type[~ever_vehicle]):
        res.unusable[f"track not a vehicle (object_type {t})"] += int(np.sum(first_type[~ever_vehicle] == t))
    never = int(np.sum(ever_vehicle & ~full.any(axis=1)))
    if never:
        res.unusable[f"vehicle track never present in {win} consecutive frames"] += never
    if not is_target.any():
        res.unusable["file with no usable window"] += 1
    for w, s in enumerate(starts):
        e = s + T_HIST
        nbr_ok = present[:, e - 1] & (otype[:, e - 1] != NOT_NEIGHBOUR_TYPE)
        for k in np.nonzero(is_target[:, w])[0]:
            hist, fut = pos[k, s:e].copy(), pos[k, e:e + T_FUT].copy()
            nbr = np.nonzero(nbr_ok & (np.arange(n_tr) != k))[0]
            nbr_xy = pos[nbr, s:e]
            nbr_valid = np.isfinite(nbr_xy[..., 0])
            nbr_xy = np.where(nbr_valid[..., None], nbr_xy, 0.0)
            h = float(heading[k, e - 1])
            res.scenarios.append(Scenario(
                scenario_id=f"{path.stem}-f{s:04d}-id{obj_ids[k]}", dt_s=DT_S, hist_xy_m=hist, fut_xy_m=fut,
                nbr_hist_xy_m=nbr_xy, nbr_valid=nbr_valid, lanes=None, heading_rad=h,
                lat_label=int(lateral_label(hist, fut, h)),
                headway_s=float(headway_label(hist, DT_S, nbr_xy[:, -1],
                                              nbr_valid[:, -1] & np.isin(otype[nbr, e - 1], VEHICLE_TYPES), h)),
                diagnostics={"file": path.relative_to(ctx.root).as_posix(), "first_frame": int(s),
                             "target_object": int(obj_ids[k]), "nbr_object_ids": [int(obj_ids[j]) for j in nbr]}))
    return res


@register_dataset
class ApolloScape(FileDataset):
    """ApolloScape Trajectory files, split by file (ours), 6 + 6 frames at 2 Hz, no map."""

    name = "apolloscape"
    version = "2"  # 2: a size cap draws its scenarios stratified by file (datasets/sampling.py)
    dt_s = DT_S
    t_hist = T_HIST
    t_fut = T_FUT
    splits = ("train", "val", "test")
    layout = "<root>/prediction_train/result_<n>_<m>_frame.txt (split into train/val/test by file name hash)"
    reference_limits = ZHANG_LIMITS

    def split_files(self, root: Path, split: str) -> list[Path]:
        return [p for p in list_files(root / "prediction_train", "*.txt") if split_of(p.name) == split]

    def parse_function(self):
        return parse

    def make_context(self, root: Path, split: str, opts: DatasetOptions, *, lanes: bool) -> Context:
        stride = int(opts.extra.get("window_stride", 1))
        if stride < 1:
            raise ValueError(f"apolloscape: window_stride must be >= 1, not {stride}")
        return Context(root=root, lanes=lanes, stride=stride)

    def extra_report(self, root: Path, split: str, outcome) -> dict[str, Any]:
        return {"split_rule": "sha256(file name)[:8] % 100: <70 train, <85 val, else test"}
