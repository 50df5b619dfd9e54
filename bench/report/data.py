"""What every report reads: the selected cells of one preset (:class:`ReportData`), a statistic over
seeds (:class:`Stat`), and the names tables share.

With several seeds every cell is computed per seed first, then mean and sample standard deviation
(ddof=1) over the seeds that have it (``n_seeds`` in the CSVs). A missing cell is "—" in Markdown
and TeX and an empty ``mean`` in the CSV; nothing is filled in.
"""

from __future__ import annotations

import datetime as _dt
import math
from dataclasses import dataclass, field
from typing import Any, Iterable

import numpy as np
import pandas as pd

from trajrobust import store
from trajrobust.registry import DEFAULT_PREDICTOR, DEFENSES, MODELS
from trajrobust.store import schema as S
from trajrobust.store.facts import Facts, facts_from_runs
from trajrobust.store.source import StoreSource

ATTACKS3 = ("ade", "lateral", "longitudinal")
TRAIN_ATTACKS3 = ("ade", "lateral", "longitudinal")
AT_TABLES = {"table3": "ade", "table4": "lateral", "table5": "longitudinal"}
ATTACK_HEAD = {"ade": "ADE attack", "lateral": "Lateral attack", "longitudinal": "Longitudinal attack"}
METRIC_HEAD = {"ade": "ADE", "lateral": "Lateral", "longitudinal": "Longitudinal"}
MISSING = "—"
CSV_FIELDS = ("table", "dataset", "method", "defense", "train_attack", "test_attack", "metric", "kind", "n_seeds",
              "mean", "std", "model")
def predictor_label(name: str) -> str:
    """A predictor's display name: its class's ``label`` where it is registered, else its name."""
    cls = MODELS.get(name) if name in MODELS else None
    return getattr(cls, "label", "") or name


# ---------------------------------------------------------------------------------------------
# Statistics

@dataclass(frozen=True)
class Stat:
    """A cell: mean and sample std over seeds (std None for one seed); n = 0 means missing."""

    mean: float | None
    std: float | None
    n: int
    per_seed: tuple[float, ...] = ()

    @staticmethod
    def of(values: Iterable[float | None]) -> "Stat":
        vals = [float(v) for v in values if v is not None and not (isinstance(v, float) and math.isnan(v))]
        if not vals:
            return Stat(None, None, 0)
        return Stat(float(np.mean(vals)), float(np.std(vals, ddof=1)) if len(vals) > 1 else None, len(vals),
                    tuple(vals))

    @property
    def missing(self) -> bool:
        return self.n == 0

    def text(self, digits: int = 2, pm: str = " ± ") -> str:
        if self.missing:
            return MISSING
        s = f"{self.mean:.{digits}f}"
        return s + (f"{pm}{self.std:.{digits}f}" if self.std is not None else "")


def fmt_csv(x: float | None) -> str:
    return "" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:.6f}"


# ---------------------------------------------------------------------------------------------
# What the store holds

@dataclass
class ReportData:
    """The FINISHED cells of one preset, one entry per (dataset, defense, train attack, seed)."""

    uri: str
    preset: str
    cells: pd.DataFrame  # the chosen run per cell, metrics merged over runs of the same model
    runs: pd.DataFrame  # every finished cell run of the preset (for records of extra attacks)
    matrix_runs: list[dict[str, Any]] = field(default_factory=list)
    source: Any = None  # a trajrobust.store.source.RunSource (default: the store at ``uri``)
    # finished runs of the preset whose defense ran with non-default --option values (sweeps): kept
    # out of the tables, drawn by the figures that sweep an option
    option_runs: pd.DataFrame = field(default_factory=pd.DataFrame)
    # ``bench audit`` runs of the preset (latest per defense, train attack and seed; see
    # trajrobust.report.audit_report)
    audits: list[dict[str, Any]] = field(default_factory=list)
    # ``bench certify`` runs of the report's models (one per model key and seed; see
    # trajrobust.report.certified)
    certified: list[dict[str, Any]] = field(default_factory=list)
    # ``bench transfer`` runs of the preset (latest per seed and predictors; see
    # trajrobust.report.transfer_table)
    transfers: list[dict[str, Any]] = field(default_factory=list)
    model: str = DEFAULT_PREDICTOR  # the predictor whose cells these are
    # Table 1's other predictors: model -> its ReportData (the same preset and source)
    other_models: dict[str, "ReportData"] = field(default_factory=dict)
    # the evaluation setting whose attacked numbers this view reads (trajrobust.settings): the
    # default setting's metrics are v1/<attack>/..., another's v1/<setting>.<attack>/...
    setting: str = "default"
    _records: dict[str, pd.DataFrame] = field(default_factory=dict)
    _facts: Any = None

    @property
    def facts(self) -> Facts:
        """Each defense's label, paper and table rows, as its runs logged them (trajrobust.store.facts)."""
        if self._facts is None:
            others = [o.runs for o in self.other_models.values()]
            self._facts = Facts(facts_from_runs(self.runs, self.option_runs, *others))
        return self._facts

    def settings(self) -> list[str]:
        """The evaluation settings the cells hold numbers for (``default`` always)."""
        from trajrobust.settings import EVAL_SETTINGS, split_scoped

        found = {"default"}
        for col in self.cells.columns:
            parts = str(col).split("/")
            # a setting counts where some cell has a number for it (a store's other runs add columns)
            if len(parts) == 3 and parts[0] == S.SCHEMA and self.cells[col].notna().any():
                found.add(split_scoped(parts[1])[0])
        return [s for s in EVAL_SETTINGS if s in found]

    def for_setting(self, setting: str) -> "ReportData":
        """The same cells read under ``setting`` (its attacked metrics and records)."""
        from dataclasses import replace as _replace

        others = {m: d.for_setting(setting) for m, d in self.other_models.items()}
        return _replace(self, setting=setting, other_models=others, _records={}, _facts=None)

    def _scoped(self, metric: str) -> str:
        """``metric`` as this view's setting names it (benign, run and train scopes are shared)."""
        if self.setting == "default":
            return metric
        parts = metric.split("/")
        if len(parts) != 3 or parts[1] in S.RESERVED_SCOPES or parts[1].startswith(("benign.", "train.")):
            return metric
        return f"{parts[0]}/{self.setting}.{parts[1]}/{parts[2]}"

    @property
    def datasets(self) -> list[str]:
        return sorted(self.cells["dataset"].unique()) if len(self.cells) else []

    def seeds(self, dataset: str | None = None) -> list[int]:
        df = self.cells if dataset is None else self.cells[self.cells["dataset"] == dataset]
        return sorted(int(s) for s in df["seed"].unique()) if len(df) else []

    def defenses(self, dataset: str) -> list[str]:
        return sorted(self.cells.loc[self.cells["dataset"] == dataset, "defense"].unique())

    def _row(self, dataset: str, defense: str, train_attack: str, seed: int) -> pd.Series | None:
        key = (dataset, defense, train_attack, int(seed))
        idx = self._index.get(key)
        return None if idx is None else self.cells.iloc[idx]

    def __post_init__(self) -> None:
        if self.source is None:

            self.source = StoreSource(self.uri)
        self._index = {(r.dataset, r.defense, r.train_attack, int(r.seed)): i
                       for i, r in enumerate(self.cells[["dataset", "defense", "train_attack", "seed"]].itertuples())}

    def value(self, dataset: str, defense: str, train_attack: str, seed: int, metric: str) -> float | None:
        metric = self._scoped(metric)
        row = self._row(dataset, defense, train_attack, seed)
        if row is None or metric not in row.index:
            return None
        v = row[metric]
        return None if v is None or (isinstance(v, float) and math.isnan(v)) else float(v)

    def run_for(self, dataset: str, defense: str, train_attack: str, seed: int,
                attack: str | None = None) -> str | None:
        """The run id whose records hold ``attack`` (the latest run of the chosen model that tested it)."""
        row = self._row(dataset, defense, train_attack, seed)
        if row is None:
            return None
        if attack is None:
            return str(row["run_id"])
        same = self.runs[(self.runs["model_key"] == row["model_key"]) & (self.runs["dataset"] == dataset)]
        for r in same.sort_values(["end_time", "run_id"], ascending=False).itertuples():
            if attack in str(r.test_attacks).split(","):
                return str(r.run_id)
        return None

    def records(self, run_id: str) -> pd.DataFrame:
        """The run's records under this view's setting: benign rows and this setting's attack rows,
        the attack named without its setting prefix."""
        if run_id not in self._records:
            rec = self.source.records(run_id)
            if "setting" in rec.columns and len(rec):
                from trajrobust.settings import split_scoped

                parsed = [split_scoped(str(a)) for a in rec["attack"]]
                keep = np.array([a == "none" or s_ == self.setting for (s_, _), a in zip(parsed, rec["attack"])])
                rec = rec[keep].copy()
                rec["attack"] = [a if a == "none" else split_scoped(str(a))[1] for a in rec["attack"]]
                rec = rec.reset_index(drop=True)
            self._records[run_id] = rec
        return self._records[run_id]

    # -- provenance ---------------------------------------------------------------------------
    def provenance(self) -> dict[str, Any]:
        df = self.cells

        def distinct(col: str) -> list[str]:
            return sorted({str(v) for v in df[col].dropna() if str(v)}) if col in df else []

        matrix = [{"dataset": m.get("dataset"), "started": _iso(m.get("start_time")), "status": m.get("status"),
                   "wall_seconds": m.get(S.run_metric("wall_seconds")), "cells": m.get(S.run_metric("cells_total")),
                   "ran": m.get(S.run_metric("cells_ran")), "reused": m.get(S.run_metric("cells_reused")),
                   "failed": m.get(S.run_metric("cells_failed")), "executor": m.get("executor"), "jobs": m.get("jobs"),
                   "torch_threads": m.get("torch_threads"), "run_id": m.get("run_id")} for m in self.matrix_runs]
        # the invocations that did work; a rerun that only reused cells adds nothing
        walls = [m["wall_seconds"] for m in matrix if m["wall_seconds"] is not None and (m["ran"] or 0) > 0]
        cell_wall = df[S.run_metric("wall_seconds")].dropna().sum() if S.run_metric("wall_seconds") in df else 0.0
        return {
            "generated_at": _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ"),
            "preset": self.preset, "datasets": self.datasets, "seeds": {d: self.seeds(d) for d in self.datasets},
            "commits": distinct(S.tag("git_commit")), "git_dirty": "true" in distinct(S.tag("git_dirty")),
            "versions": {k: distinct(S.tag(k)) for k in ("version", "torch_version", "mlflow_version",
                                                         "python_version")},
            "devices": distinct(S.tag("device")), "runs": int(len(df)),
            "first_run": _iso(df["start_time"].min()) if len(df) else None,
            "last_run": _iso(df["end_time"].max()) if len(df) else None,
            "wall_seconds": float(sum(walls)) if walls else None, "matrix_runs": matrix,
            "cells_wall_seconds": float(cell_wall), "metric_schema": S.SCHEMA,
            "tables_code": store.git_info(), "tracking_uri": self.uri, "cells": self.cell_provenance(),
        }

    def cell_provenance(self) -> list[dict[str, Any]]:
        """Per table cell: its run, keys, dataset cache keys, and the resolved preset and budgets it
        ran under (from the run's logged config.json)."""
        out = []
        for r in self.cells.to_dict("records"):
            spec = (self.source.config(str(r["run_id"])) or {}).get("spec") or {}
            out.append({"dataset": r["dataset"], "defense": r["defense"], "train_attack": r["train_attack"],
                        "seed": int(r["seed"]), "run_id": r["run_id"], "result_key": r["result_key"],
                        "model_key": r["model_key"], "git_commit": r.get(S.tag("git_commit")) or None,
                        "dataset_cache_keys": spec.get("dataset_cache_keys"), "preset": spec.get("preset"),
                        "eval_budget": spec.get("eval_budget"), "train_budget": spec.get("train_budget"),
                        "limits": spec.get("limits"), "label_fraction": spec.get("label_fraction"),
                        "success_tau_m": spec.get("success_tau_m"), "defense_config": spec.get("defense_config")})
        return out

    def provenance_line(self, prov: dict[str, Any] | None = None) -> str:
        p = prov or self.provenance()
        commits = ", ".join(c[:10] for c in p["commits"]) or "unknown commit"
        wall = f"{p['wall_seconds']:.0f} s" if p["wall_seconds"] is not None else "unknown"
        seeds = "; ".join(f"{d}: {','.join(map(str, s))}" for d, s in p["seeds"].items()) or "none"
        v = p["versions"]
        dirty = p["git_dirty"] or p.get("tables_code", {}).get("git_dirty") == "true"
        return (f"Provenance: commit {commits}{' (uncommitted changes)' if dirty else ''}, "
                f"preset {p['preset']}, seeds {seeds}, {p['runs']} runs up to {p['last_run']}, "
                f"matrix wall time {wall}, "
                f"trajrobust {'/'.join(v['version']) or '?'}, torch {'/'.join(v['torch_version']) or '?'}, "
                f"mlflow {'/'.join(v['mlflow_version']) or '?'}; generated {p['generated_at']} (meta.json).")


def _iso(ms: Any) -> str | None:
    if ms is None or (isinstance(ms, float) and math.isnan(ms)):
        return None
    return _dt.datetime.fromtimestamp(float(ms) / 1000, _dt.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ")


# ---------------------------------------------------------------------------------------------
# Cells

def per_seed(data: ReportData, dataset: str, defense: str, metric: str,
             train_attack: str | None = None) -> dict[int, float | None]:
    """Seed -> the value of one table cell: for defenses trained under an attack and
    ``train_attack`` None, the mean over the three train attacks (None when any is missing)."""

    uses = defense in DEFENSES and DEFENSES.get(defense).uses_train_attack
    out: dict[int, float | None] = {}
    for seed in data.seeds(dataset):
        if not uses:
            out[seed] = data.value(dataset, defense, "none", seed, metric)
        elif train_attack is not None:
            out[seed] = data.value(dataset, defense, train_attack, seed, metric)
        else:
            vals = [data.value(dataset, defense, ta, seed, metric) for ta in TRAIN_ATTACKS3]
            out[seed] = None if any(v is None for v in vals) else float(np.mean(vals))
    return out


def cell_document(data: ReportData, docs: list[dict[str, Any]], dataset: str, defense: str, train_attack: str,
                  seed: int) -> dict[str, Any] | None:
    """The side run (audit, certify) among ``docs`` of that cell's own model (its model key): one
    naming the cell but of another model never counts for it."""
    c = data.cells
    mine = c[(c["dataset"] == dataset) & (c["defense"] == defense) & (c["train_attack"] == train_attack)
             & (c["seed"].astype(int) == int(seed))]
    keys = set(map(str, mine["model_key"]))
    return next((d for d in docs if (d["dataset"], d["defense"], d["train_attack"], int(d["seed"]))
                 == (dataset, defense, train_attack, int(seed)) and str(d.get("model_key")) in keys), None)


def cell(data: ReportData, dataset: str, defense: str, metric: str, train_attack: str | None = None) -> Stat:
    return Stat.of(per_seed(data, dataset, defense, metric, train_attack).values())
