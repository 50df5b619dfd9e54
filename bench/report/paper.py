"""The paper's own published numbers (``paper_tables.csv``), shown only in labelled reference columns."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pandas as pd

from trajrobust.report.data import AT_TABLES, ATTACKS3, MISSING

# ---------------------------------------------------------------------------------------------
# The paper's numbers (reference only)

def paper_tables_path() -> Path:
    return Path(__file__).with_name("paper_tables.csv")


def load_paper_tables() -> pd.DataFrame:
    """The paper's numbers as transcribed in ``paper_tables.csv`` (package copy of the spec's)."""
    return pd.read_csv(paper_tables_path(), dtype={"train_attack": str}, keep_default_na=False)


def _num(x: Any) -> str:
    return MISSING if x in ("", None) else f"{float(x):g}"


def paper_reference_markdown() -> str:
    p = load_paper_tables()
    out = ["# Published numbers of the SSAT paper (reference only)", "",
           "These are the paper's own numbers as printed (transcribed in `paper_tables.csv`), **not results of "
           "this benchmark**; our tables are `table1.md` ... `table5.md`. The paper's tables disagree with each "
           "other in places (docs/METHOD.md §7): they are shown as printed, never reconciled.", ""]
    t1 = p[p["table"] == "table1"]
    out += ["## Table 1 (paper): benign / attack, dataset not named in the paper", "",
            "| Method | ADE | Lateral | Longitudinal |", "|---|---|---|---|"]
    for method in dict.fromkeys(t1["method"]):
        r = t1[t1["method"] == method].set_index("test_attack")
        out.append(f"| {method} | " + " | ".join(f"{_num(r.loc[a, 'value_before'])} / {_num(r.loc[a, 'value'])}"
                                                  if a in r.index else MISSING for a in ATTACKS3) + " |")
    t2 = p[p["table"] == "table2"]
    datasets = list(dict.fromkeys(t2["dataset"]))
    cols = [("ade", "ADE atk"), ("lateral", "Lat atk"), ("longitudinal", "Lon atk"), ("none", "Benign")]
    out += ["", "## Table 2 (paper)", "",
            "| Method | " + " | ".join(f"{ds}: {h}" for ds in datasets for _, h in cols) + " |",
            "|" + "---|" * (1 + len(datasets) * len(cols))]
    for method in dict.fromkeys(t2["method"]):
        r = t2[t2["method"] == method]
        vals = []
        for ds in datasets:
            for c, _ in cols:
                v = r[(r["dataset"] == ds) & (r["test_attack"] == c)]["value"]
                vals.append(_num(v.iloc[0]) if len(v) else MISSING)
        out.append(f"| {method} | " + " | ".join(vals) + " |")
    for name, ta in AT_TABLES.items():
        t = p[p["table"] == name]
        out += ["", f"## Table {name[-1]} (paper): train attack {ta}, without AT → with AT", "",
                "| Dataset | Method | ADE attack | Lateral attack | Longitudinal attack |", "|---|---|---|---|---|"]
        for (ds, method), r in t.groupby(["dataset", "method"], sort=False):
            r = r.set_index("test_attack")
            out.append(f"| {ds} | {method} | " + " | ".join(
                f"{_num(r.loc[a, 'value_before'])} → {_num(r.loc[a, 'value'])}" if a in r.index else MISSING
                for a in ATTACKS3) + " |")
    out.append("")
    return "\n".join(out)
