"""Base class of the file-based adapters: root, splits, fingerprint, parse loop, limits, report.

A subclass says where a split's files are (:meth:`FileDataset.split_files`), how one file becomes
scenarios (a module-level ``parse(path, ctx) -> FileResult`` function, so worker processes can run
it) and which vehicle tracks feed the physical limits. This class does the rest the same way for
every dataset: the cache fingerprint over the raw files, the 2-process parse with a progress bar,
skip/raise on malformed files, unusable counts, and limits: the adapter's declared reference limits,
else computed from the whole training split, never from a capped subset (from the split at hand,
with a warning, when the root has no training split).
"""

from __future__ import annotations

import warnings
from pathlib import Path
from typing import Any, Callable, ClassVar

import numpy as np

from trajrobust.datasets.base import Dataset, DatasetOptions, ScenarioSet
from trajrobust.datasets.fingerprint import fingerprint_files
from trajrobust.datasets.limits import PhysicalLimits, limits_from_tracks
from trajrobust.datasets.raw import (
    FileResult,
    ParseOutcome,
    limits_cached,
    parse_files,
    print_summary,
    report_of,
    require_root,
)
from trajrobust.datasets.sampling import SAMPLING_RULE, files_covered, keyed_order, sampling_key, stratified_indices
from trajrobust.datasets.scenario import cv_ade_of


class FileDataset(Dataset):
    """A dataset read from raw files under ``opts.root`` (see the subclasses' ``layout``)."""

    layout: ClassVar[str] = ""  # the expected folder layout, quoted in errors
    train_split: ClassVar[str] = "train"  # the split the physical limits come from
    no_future_splits: ClassVar[tuple[str, ...]] = ()  # splits whose files hold no future
    # each file is one scenario (Argoverse): a capped split reads files in a keyed order until the
    # cap instead of parsing the whole split (trajrobust.datasets.sampling)
    one_scenario_per_file: ClassVar[bool] = False

    # -- what a subclass provides --------------------------------------------------------------
    def split_files(self, root: Path, split: str) -> list[Path]:
        raise NotImplementedError

    def parse_function(self) -> Callable[[Path, Any], FileResult]:
        raise NotImplementedError

    def make_context(self, root: Path, split: str, opts: DatasetOptions, *, lanes: bool) -> Any:
        """Picklable per-split parameters handed to the parse function."""
        raise NotImplementedError

    def init_function(self) -> Callable[[Any], None] | None:
        """Runs once per process before parsing (e.g. loading a map); None = nothing to do."""
        return None

    def extra_fingerprint(self, root: Path) -> dict[str, Any]:
        """Other raw input the scenarios depend on (e.g. map files)."""
        return {}

    def extra_report(self, root: Path, split: str, outcome: ParseOutcome) -> dict[str, Any]:
        return {}

    # -- shared --------------------------------------------------------------------------------
    def root_of(self, opts: DatasetOptions) -> Path:
        return require_root(self.name, opts.root, self.layout)

    def available_splits(self, root: Path) -> list[str]:
        return [s for s in self.splits if self.split_files(root, s)]

    def files_of(self, root: Path, split: str) -> list[Path]:
        if split not in self.splits:
            raise ValueError(f"dataset {self.name!r} has no split {split!r}; splits: {', '.join(self.splits)}")
        files = self.split_files(root, split)
        if not files:
            have = ", ".join(self.available_splits(root)) or "none"
            raise FileNotFoundError(f"dataset {self.name!r}: no files for split {split!r} under {root} "
                                    f"(splits found: {have}); expected layout: {self.layout}")
        return files

    def fingerprint(self, split: str, opts: DatasetOptions) -> dict[str, Any]:
        root = self.root_of(opts)
        # no root path: the same files in another folder (a user's download, a copy) are the same data
        fp: dict[str, Any] = {"adapter": self.name, "version": self.version,
                              split: fingerprint_files(self.split_files(root, split), root)}
        if split != self.train_split:  # the limits come from the training split
            fp[self.train_split] = fingerprint_files(self.split_files(root, self.train_split), root)
        fp.update(self.extra_fingerprint(root))
        return fp

    def _parse(self, root: Path, split: str, opts: DatasetOptions, *, lanes: bool, capped: bool = True) -> ParseOutcome:
        """The split's scenarios; under a size cap a keyed draw stratified by file
        (:mod:`trajrobust.datasets.sampling`), kept in file order."""
        files = self.files_of(root, split)
        cap = opts.sizes.get(split) if capped else None
        parse = lambda paths, stop: parse_files(  # noqa: E731
            self.parse_function(), paths, self.make_context(root, split, opts, lanes=lanes), on_error=opts.on_error,
            cap=stop, desc=f"{self.name} {split}", init=self.init_function())
        if cap is None:
            return parse(files, None)
        key = sampling_key(self.name, split, cap)
        if self.one_scenario_per_file:  # read files in a keyed order until the cap: a uniform draw of files
            order = keyed_order(len(files), key)
            out = parse([files[i] for i in order], cap)
            source = np.repeat(order[:len(out.per_file)], out.per_file)[:len(out.scenarios)]
            keep = np.argsort(source, kind="stable")
            out.scenarios = [out.scenarios[i] for i in keep]
            covered = int(sum(1 for n in out.per_file if n))
        else:
            out = parse(files, None)
            keep = stratified_indices(out.per_file, cap, key)
            out.scenarios = [out.scenarios[i] for i in keep]
            covered = files_covered(out.per_file, keep)
        out.sampling = {"rule": SAMPLING_RULE, "cap": int(cap), "files_with_scenarios": covered}
        return out

    def _limits_from(self, outcome: ParseOutcome, opts: DatasetOptions, split: str) -> PhysicalLimits:
        if not outcome.tracks:
            raise ValueError(f"dataset {self.name!r}: no vehicle track of 4 or more frames in split {split!r} "
                             f"to compute physical limits from")
        how = "max" if opts.limits_percentile is None else f"p{opts.limits_percentile:g}"
        return limits_from_tracks(outcome.tracks, outcome.dts, percentile=opts.limits_percentile,
                                  source=f"{how} over {len(outcome.tracks)} vehicle tracks of {self.name} "
                                         f"{split} ({outcome.files_read} files)")

    def limits(self, root: Path, split: str, opts: DatasetOptions, outcome: ParseOutcome) -> PhysicalLimits:
        """The declared reference limits, else limits from the *whole* training split's vehicle
        tracks (docs/METHOD.md §3), cached by its files. A preset's size cap never enters: the
        limits describe the dataset, not the subset a preset trains on."""
        declared = self.declared_limits(opts)
        if declared is not None:
            return declared
        train_files = self.split_files(root, self.train_split)
        if not train_files:
            warnings.warn(f"{self.name}: root {root} has no {self.train_split!r} split; physical limits come "
                          f"from split {split!r} instead", UserWarning, stacklevel=3)
            return self._limits_from(self._uncapped(root, split, opts, outcome), opts, split)
        key = {"dataset": self.name, "version": self.version, "percentile": opts.limits_percentile,
               "on_error": opts.on_error, "files": fingerprint_files(train_files, root),
               "extra": self.extra_fingerprint(root)}
        if split == self.train_split:
            compute = lambda: self._limits_from(self._uncapped(root, split, opts, outcome), opts, split)  # noqa: E731
        else:
            compute = lambda: self._limits_from(  # noqa: E731
                self._parse(root, self.train_split, opts, lanes=False, capped=False), opts, self.train_split)
        return limits_cached(Path(opts.cache_dir), self.name, key, compute)

    def _uncapped(self, root: Path, split: str, opts: DatasetOptions, outcome: ParseOutcome) -> ParseOutcome:
        """``outcome`` when it read every file of ``split``, else the whole split parsed again."""
        if outcome.files_read == outcome.files_total:
            return outcome
        return self._parse(root, split, opts, lanes=False, capped=False)

    def build(self, split: str, opts: DatasetOptions) -> ScenarioSet:
        root = self.root_of(opts)
        outcome = self._parse(root, split, opts, lanes=True)
        limits = self.limits(root, split, opts, outcome)
        scen = outcome.scenarios
        report = report_of(outcome, has_future=split not in self.no_future_splits,
                           limits_source=limits.source, cv_ade_m=cv_ade_of(scen),
                           **self.extra_report(root, split, outcome))
        print_summary(self.name, split, report)
        dt = float(np.mean([s.dt_s for s in scen])) if scen else float(self.dt_s)
        return ScenarioSet(dataset=self.name, split=split, scenarios=scen, limits=limits, dt_s=dt,
                           t_hist=self.t_hist, t_fut=self.t_fut, has_map=any(s.lanes is not None for s in scen),
                           report=report)
