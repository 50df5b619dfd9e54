"""Several run exports read as one (``bench tables --from A --from B``): how a submission's runs join
a committed results folder. **A merge only adds.**

The first export is the folder; every later one is a submission, which may add cells of its own
entries only:

- a cell the folder (or an earlier export) already has is left out when it is the same cell (the
  same model and result keys, the same records: a submitter's ``original`` run again as the
  mitigation's reference) and refused, naming both runs, when anything differs;
- a cell of an entry the folder already has (a fourth seed of Standard AT, say) is refused;
- a new entry's cells must be of the folder's preset, seeds and threat model (evaluation budget,
  limits, success threshold, settings); anything else is refused, naming the run and what differs;
- audits and certify runs the folder does not hold are accepted only for the submission's own models;
  transfers never (the transfer table is the folder's).

A seed is compared as the whole number it is (0, 0.0 and "0" are one seed).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from trajrobust.registry import DEFAULT_PREDICTOR
from trajrobust.store.source import ExportSource

#: what makes two runs the same cell (the report holds one run of each)
CELL = ["dataset", "model", "defense", "defense_options", "train_attack", "seed"]
#: ... and the same entry (one card)
ENTRY = ["dataset", "model", "defense", "defense_options"]


class MergeRefused(ValueError):
    """A submission's export would change what the folder holds."""


def _cells_of(df: pd.DataFrame) -> pd.DataFrame:
    model = df["model"].fillna(DEFAULT_PREDICTOR) if "model" in df.columns else DEFAULT_PREDICTOR
    options = df["defense_options"].fillna("{}").replace("", "{}") if "defense_options" in df.columns else "{}"
    out = df.assign(model=model, defense_options=options)[CELL]
    return out.assign(seed=pd.to_numeric(out["seed"]).astype("int64")).astype(str)


def _label(cell: tuple[str, ...]) -> str:
    ds, model, defense, options, attack, seed = cell
    return f"{ds}/{defense}{'' if options == '{}' else options}/{attack}/seed {seed}" + \
        ("" if model == DEFAULT_PREDICTOR else f" ({model})")


def threat_model_of(config: dict[str, Any]) -> dict[str, Any]:
    """What a run's numbers were measured under: the threat model its card would declare
    (trajrobust.report.cards.threat_model), at key precision."""
    from trajrobust.report.cards import threat_model
    from trajrobust.runkey import at_key_precision

    return at_key_precision(threat_model((config or {}).get("spec") or {}))


def _same_records(a: pd.DataFrame, b: pd.DataFrame) -> bool:
    """The same per-scenario numbers (run ids aside), NaN equal to NaN."""
    if len(a) != len(b) or (set(a.columns) ^ set(b.columns)) - {"run_id"}:
        return False
    cols = [c for c in a.columns if c != "run_id"]
    key = [c for c in ("attack", "scenario_id") if c in cols]
    x, y = (f[cols].sort_values(key, kind="mergesort").reset_index(drop=True) for f in (a, b))
    for c in cols:
        u, v = x[c].to_numpy(), y[c].to_numpy()
        if u.dtype.kind == "f" or v.dtype.kind == "f":
            u, v = u.astype(float), v.astype(float)
            if not np.array_equal(u, v, equal_nan=True):
                return False
        elif not (u.astype(str) == v.astype(str)).all():
            return False
    return True


def _same_logged(a: pd.Series, b: dict[str, Any]) -> bool:
    """The same logged metrics (``v1/...``), NaN equal to NaN."""
    names = sorted({str(k) for k in a.index if str(k).startswith("v1/")} | {k for k in b if str(k).startswith("v1/")})
    x = pd.to_numeric(pd.Series([a.get(k) for k in names]), errors="coerce").to_numpy(float)
    y = pd.to_numeric(pd.Series([b.get(k) for k in names]), errors="coerce").to_numpy(float)
    return bool(np.array_equal(x, y, equal_nan=True))


def _once(docs: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Each run once (two exports made from one store share their matrix, audit and transfer runs)."""
    seen: set[str] = set()
    out = []
    for d in docs:
        key = str(d.get("run_id", id(d)))
        if key not in seen:
            seen.add(key)
            out.append(d)
    return out


class MergedSource:
    """The exports at ``folders``, the first taking precedence cell by cell."""

    def __init__(self, folders: list[str | Path]):
        if len(folders) < 2:
            raise ValueError("a merge needs two exports or more")
        real = [Path(f).resolve() for f in folders]
        twice = next((f for i, f in enumerate(real) if f in real[:i]), None)
        if twice is not None:
            raise ValueError(f"--from {twice}: given twice (a merge reads each export once)")
        self.parts = [ExportSource(f) for f in folders]
        self.uri = " + ".join(str(p.folder) for p in self.parts)
        self._owner: dict[str, ExportSource] = {}
        self._frames: dict[Path, pd.DataFrame] = {}
        base = self.parts[0]
        kept = [base.cells(None)]
        self._owner.update({str(r): base for r in kept[0]["run_id"]})
        cells = dict(zip(map(tuple, _cells_of(kept[0]).itertuples(index=False)), map(str, kept[0]["run_id"])))
        entries = {c[:4] for c in cells}
        presets = set(map(str, kept[0]["preset"]))
        seeds = {ds: set(g.astype(int)) for ds, g in kept[0].groupby("dataset")["seed"]}
        threat = {str(r["dataset"]): (str(r["run_id"]), threat_model_of(base.config(str(r["run_id"]))))
                  for r in kept[0].drop_duplicates("dataset").to_dict("records")}
        self._own_models: set[str] = set()  # the submissions' own models and entries: their audits may join
        self._own_entries: set[tuple[str, str]] = set()
        for part in self.parts[1:]:
            runs = part.cells(None)
            keep = []
            for r, cell in zip(runs.to_dict("records"), map(tuple, _cells_of(runs).itertuples(index=False))):
                keep.append(self._admit(part, r, cell, cells, entries, presets, seeds, threat))
                if keep[-1]:
                    cells[cell] = str(r["run_id"])
                    self._owner[str(r["run_id"])] = part
                    self._own_models.add(str(r["model_key"]))
                    self._own_entries.add((cell[0], cell[2]))
            kept.append(runs[np.array(keep, dtype=bool)] if len(runs) else runs)
            entries |= {c[:4] for c in cells}
        self._runs = pd.concat(kept, ignore_index=True)

    def _indexed(self, part: ExportSource) -> pd.DataFrame:
        """``part``'s runs by run id, read once (every submitted cell looks its twin up)."""
        if part.folder not in self._frames:
            self._frames[part.folder] = part.cells(None).set_index("run_id")
        return self._frames[part.folder]

    def _admit(self, part: ExportSource, r: dict[str, Any], cell: tuple[str, ...], cells: dict[tuple[str, ...], str],
               entries: set[tuple[str, ...]], presets: set[str], seeds: dict[str, set[int]],
               threat: dict[str, tuple[str, dict[str, Any]]]) -> bool:
        """Whether ``part``'s run ``r`` joins (True), is the folder's own cell again (False), or is
        refused (:class:`MergeRefused`, naming it)."""
        run_id, where = str(r["run_id"]), f"{part.folder}: run {r['run_id']} ({_label(cell)})"
        if run_id in self._owner and not (cell in cells and cells[cell] == run_id):
            raise MergeRefused(f"{where}: run id also in {self._owner[run_id].folder}, as another cell")
        if cell in cells:
            other = cells[cell]
            owner = self._owner[other]
            theirs = self._indexed(owner).loc[other]
            same = (str(theirs["model_key"]) == str(r["model_key"]) and str(theirs["result_key"]) == str(r["result_key"])
                    and _same_records(owner.records(other), part.records(run_id))
                    and _same_logged(theirs, r))
            if same:  # the folder's cell again (or the same run: two exports of one store): the folder's run stays
                return False
            raise MergeRefused(f"{where} would change the cell {owner.folder} already holds (run {other}): a "
                               "submission only adds cells of its own entries. Its model, its records or both "
                               "differ (another machine or torch version trains another model: docs/DETERMINISM.md); "
                               "leave it out of your export (bench tables --export-runs --exclude-run "
                               f"{run_id})")
        if cell[:4] in entries:
            raise MergeRefused(f"{where} adds a cell to the entry {cell[2]} that an earlier export holds: a "
                               "submission adds cells of its own entries only")
        if str(r["preset"]) not in presets:
            raise MergeRefused(f"{where}: preset {r['preset']}, the folder's is {', '.join(sorted(presets))}")
        if cell[0] not in seeds or int(cell[5]) not in seeds[cell[0]]:
            raise MergeRefused(f"{where}: seed {cell[5]} is not one of the folder's seeds "
                               f"{sorted(seeds.get(cell[0], []))} for {cell[0]}")
        mine, (ref_id, ref) = threat_model_of(part.config(run_id)), threat[cell[0]]
        from trajrobust.report.load import differing_fields

        fields = differing_fields(ref, mine)
        if fields:
            raise MergeRefused(f"{where}: another threat model than the folder's (run {ref_id}): it differs in "
                               f"{', '.join(fields[:6])}")
        return True

    def cells(self, datasets: list[str] | None) -> pd.DataFrame:
        df = self._runs.copy()
        return df[df["dataset"].isin(datasets)].reset_index(drop=True) if datasets else df

    def _part(self, run_id: str) -> ExportSource:
        if run_id not in self._owner:
            raise ValueError(f"{self.uri}: no run {run_id}")
        return self._owner[run_id]

    def records(self, run_id: str) -> pd.DataFrame:
        return self._part(run_id).records(run_id)

    def config(self, run_id: str) -> dict[str, Any]:
        return self._part(run_id).config(run_id)

    def export(self, run_id: str, attack: str) -> dict[str, np.ndarray] | None:
        return self._part(run_id).export(run_id, attack)

    def matrix_runs(self, datasets: list[str] | None, preset: str) -> list[dict[str, Any]]:
        return _once([m for p in self.parts for m in p.matrix_runs(datasets, preset)])

    def _of_own_model(self, doc: dict[str, Any]) -> bool:
        """A side run (audit, certify) of a submission's own model and entry."""
        return str(doc.get("model_key")) in self._own_models and \
            (str(doc.get("dataset")), str(doc.get("defense"))) in self._own_entries

    def _first(self, records: str, run_id: str) -> pd.DataFrame | None:
        # a side run admitted by audits() or certified() keeps its records, from the export that holds them
        return next((r for r in (getattr(p, records)(run_id) for p in self.parts) if r is not None), None)

    def audits(self, datasets: list[str] | None, preset: str) -> list[dict[str, Any]]:
        return self._only_own(lambda p: p.audits(datasets, preset), "audit", self._of_own_model)

    def audit_records(self, run_id: str) -> pd.DataFrame | None:
        return self._first("audit_records", run_id)

    def certified(self, datasets: list[str] | None, preset: str) -> list[dict[str, Any]]:
        return self._only_own(lambda p: p.certified(datasets, preset), "certify", self._of_own_model)

    def certify_records(self, run_id: str) -> pd.DataFrame | None:
        return self._first("certify_records", run_id)

    def transfers(self, datasets: list[str] | None, preset: str) -> list[dict[str, Any]]:
        # a transfer table is the folder's: a submission cannot add to it
        return self._only_own(lambda p: p.transfers(datasets, preset), "transfer", lambda t: False)

    def _only_own(self, read: Any, what: str, own: Any) -> list[dict[str, Any]]:
        """The folder's documents, and a submission's only where ``own`` says they are of its models."""
        base = read(self.parts[0])
        have = {str(d.get("run_id")) for d in base}
        out = list(base)
        for part in self.parts[1:]:
            for d in read(part):
                if str(d.get("run_id")) in have:
                    continue
                if not own(d):
                    raise MergeRefused(f"{part.folder}: {what} run {d.get('run_id')} is not of the submission's own "
                                       f"models (model {d.get('model_key')}): a submission adds only its own entries")
                have.add(str(d.get("run_id")))
                out.append(d)
        return out

    def weights_bytes(self, model_key: str) -> bytes | None:
        return None  # exports hold no weights

    def weights_digests(self, run_ids: list[str]) -> dict[str, str | None]:
        out: dict[str, str | None] = {}
        for part in self.parts:
            mine = [r for r in run_ids if self._owner.get(r) is part]
            out.update(part.weights_digests(mine) if mine else {})
        return out
