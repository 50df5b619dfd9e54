"""Several run exports read as one (``bench tables --from A --from B``): how a submission's runs join
a committed results folder.

The first export wins: a later export's cell of the same dataset, predictor, defense, train attack
and seed (its ``original`` cells, say, run again for the submission) is left out, so the folder's
own numbers stay what they were and only the new entries are added. Everything else (matrix runs,
audits, transfers, the weights' digests) is the union.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from trajrobust.registry import DEFAULT_PREDICTOR
from trajrobust.store.source import ExportSource

#: what makes two runs the same cell (the report keeps one configuration of each)
CELL = ["dataset", "model", "defense", "train_attack", "seed"]


def _cells_of(df: pd.DataFrame) -> pd.DataFrame:
    model = df["model"].fillna(DEFAULT_PREDICTOR) if "model" in df.columns else DEFAULT_PREDICTOR
    return df.assign(model=model)[CELL].astype(str)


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
        kept, seen = [], set()
        self._owner: dict[str, ExportSource] = {}
        for part in self.parts:
            runs = part.cells(None)
            keys = [tuple(r) for r in _cells_of(runs).itertuples(index=False)] if len(runs) else []
            mine = [k not in seen for k in keys]
            seen |= set(keys)
            runs = runs[np.array(mine, dtype=bool)] if len(runs) else runs
            clash = set(map(str, runs["run_id"])) & set(self._owner)
            if clash:
                raise ValueError(f"{part.folder}: run {sorted(clash)[0]} is also in an earlier export")
            self._owner.update({str(r): part for r in runs["run_id"]})
            kept.append(runs)
        self._runs = pd.concat(kept, ignore_index=True)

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

    def audits(self, datasets: list[str] | None, preset: str) -> list[dict[str, Any]]:
        return _once([a for p in self.parts for a in p.audits(datasets, preset)])

    def transfers(self, datasets: list[str] | None, preset: str) -> list[dict[str, Any]]:
        return _once([t for p in self.parts for t in p.transfers(datasets, preset)])

    def weights_bytes(self, model_key: str) -> bytes | None:
        return None  # exports hold no weights

    def weights_digests(self, run_ids: list[str]) -> dict[str, str | None]:
        out: dict[str, str | None] = {}
        for part in self.parts:
            mine = [r for r in run_ids if self._owner.get(r) is part]
            out.update(part.weights_digests(mine) if mine else {})
        return out
