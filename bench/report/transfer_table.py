"""The transfer table in the report: ``table_transfer.md`` and ``table_transfer.csv``.

Reads the ``bench transfer`` runs that :class:`~trajrobust.report.data.ReportData` holds (latest per
seed and set of predictors; :mod:`trajrobust.transfer` says what a row measures). A run counts
only where every model it attacked is the original model of a cell in this report (its model key),
so the table describes the tables' own models; the others are left out, and the table says how
many.
"""

from __future__ import annotations

import csv
import io
from pathlib import Path
from typing import Any

import numpy as np

from trajrobust.io import atomic_write_text
from trajrobust.report.data import ReportData, predictor_label
from trajrobust.store.schema import TRANSFER_ROW_FIELDS


def original_model_keys(data: ReportData) -> set[str]:
    """The model keys of the original cells of the report's predictors (Table 1's rows)."""
    views = [data, *data.other_models.values()]
    return {str(k) for v in views if len(v.cells) for k in v.cells.loc[v.cells["defense"] == "original", "model_key"]}


def usable_transfers(data: ReportData) -> tuple[list[dict[str, Any]], int]:
    """(the transfer runs whose every model is one of the report's original models, how many others)."""
    keys = original_model_keys(data)
    ok = [t for t in data.transfers if set(map(str, t["doc"]["model_keys"].values())) <= keys]
    ok.sort(key=lambda t: (t["dataset"], int(t["seed"]), t["models"]))
    return ok, len(data.transfers) - len(ok)


def _cell(row: dict[str, Any]) -> str:
    return (f"{row['benign']:.2f} → {row['replayed']:.2f} (white-box {row['white_box_target']:.2f}; "
            f"on {predictor_label(row['source'])} {row['white_box_source']:.2f})")


def render_markdown(transfers: list[dict[str, Any]], left_out: int, provenance: str = "") -> str:
    attacks = list(dict.fromkeys(r["attack"] for t in transfers for r in t["doc"]["rows"]))
    metric = {r["attack"]: r["metric"] for t in transfers for r in t["doc"]["rows"]}
    head = ["Seed", "Perturbations found on", "Replayed on"] + [f"{a} attack: {metric[a]} (m)" for a in attacks]
    lines = ["# Transfer: attacks found on one predictor, replayed on another", "",
             "Each predictor's original model (the cells of Table 1); the evaluation attack's seeded subset of the "
             "test split, default evaluation setting. Each cell: the target's benign → replayed value of the "
             "attack's own metric, beside the target's own white-box attack and the source's, all on the same "
             "scenarios. Made by `bench transfer` (one run per seed), rendered by `bench tables`.", ""]
    if left_out:
        lines += [f"{left_out} transfer run(s) of this preset left out: they attacked models that are not this "
                  "report's original cells (another commit or cache).", ""]
    lines += ["| " + " | ".join(head) + " |", "|" + "|".join("---" for _ in head) + "|"]
    for t in transfers:
        pairs = list(dict.fromkeys((r["source"], r["target"]) for r in t["doc"]["rows"]))
        for src, dst in pairs:
            by_attack = {r["attack"]: r for r in t["doc"]["rows"] if (r["source"], r["target"]) == (src, dst)}
            cells = [_cell(by_attack[a]) if a in by_attack else "—" for a in attacks]
            lines.append("| " + " | ".join([str(t["seed"]), predictor_label(src), predictor_label(dst), *cells]) + " |")
    if len({t["seed"] for t in transfers}) > 1:
        lines += ["", "Mean over seeds (replayed / target's white-box):", ""]
        rows = [r for t in transfers for r in t["doc"]["rows"]]
        for src, dst, a in dict.fromkeys((r["source"], r["target"], r["attack"]) for r in rows):
            sel = [r for r in rows if (r["source"], r["target"], r["attack"]) == (src, dst, a)]
            lines.append(f"- {predictor_label(src)} → {predictor_label(dst)}, {a} attack: "
                         f"{np.mean([r['replayed'] for r in sel]):.2f} / {np.mean([r['white_box_target'] for r in sel]):.2f} m "
                         f"({len(sel)} seeds)")
    if provenance:
        lines += ["", provenance]
    return "\n".join(lines) + "\n"


def render_csv(transfers: list[dict[str, Any]]) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["dataset", "preset", "seed", *TRANSFER_ROW_FIELDS])
    for t in transfers:
        for r in t["doc"]["rows"]:
            w.writerow([t["dataset"], t["preset"], t["seed"],
                        *(f"{r[k]:.6f}" if isinstance(r[k], float) else r[k] for k in TRANSFER_ROW_FIELDS)])
    return buf.getvalue()


def write_transfer_table(data: ReportData, out: Path, provenance: str = "") -> list[Path]:
    """``table_transfer.md`` and ``.csv`` when ``data`` holds usable transfer runs; nothing otherwise."""
    transfers, left_out = usable_transfers(data)
    if not transfers:
        return []
    files = [("table_transfer.md", render_markdown(transfers, left_out, provenance)),
             ("table_transfer.csv", render_csv(transfers))]
    for name, text in files:
        atomic_write_text(out / name, text)
    return [out / name for name, _ in files]
