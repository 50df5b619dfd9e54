"""The paper's Tables 1-5 (docs/METHOD.md §7) as Markdown, TeX and tidy CSV.

Layouts:
- Table 1: ``original`` per dataset; ADE / Lateral / Longitudinal attack, each "benign / attack"
  (both on the attacked subset).
- Table 2: the eight defense rows (all but Unsup-SSAT) x {ADE attack: ADE, Lateral attack: lateral,
  Longitudinal attack: longitudinal, Benign: ADE} per dataset; for defenses trained under an attack
  a cell is the mean over the three train attacks, and missing when any of them is missing.
- Tables 3, 4, 5 (train attack ade, lateral, longitudinal): Standard AT, SSAT, Unsup-SSAT per
  dataset; cells "without AT -> with AT", without AT = ``original`` for Standard AT and the shared
  benign AAE model ``ssat-benign`` for SSAT and Unsup-SSAT.

The CSVs are tidy (one row per number), sorted in a fixed order, numbers with six decimals, no
provenance, so the same store contents always give the same bytes.
"""

from __future__ import annotations

import csv
import io
from dataclasses import dataclass
from typing import Any

import pandas as pd

from trajrobust.registry import DEFENSES
from trajrobust.report.data import (
    AT_TABLES,
    ATTACK_HEAD,
    ATTACKS3,
    CSV_FIELDS,
    DEFAULT_PREDICTOR,
    METRIC_HEAD,
    MISSING,
    ReportData,
    Stat,
    cell,
    fmt_csv,
    per_seed,
    predictor_label,
)
from trajrobust.report.paper import load_paper_tables
from trajrobust.report.stats import added_point
from trajrobust.store import schema as S
from trajrobust.store.facts import Facts


def table2_metric(column: str) -> str:
    return S.benign_metric("ade") if column == "benign" else S.table_value_metric(column)


# ---------------------------------------------------------------------------------------------
# Rendering helpers

@dataclass
class Table:
    name: str
    title: str
    header: list[str]
    rows: list[list[str]]
    csv_rows: list[dict[str, Any]]
    tex_header: str | None = None  # a multi-column header line for TeX
    note: str = ""
    model: str = DEFAULT_PREDICTOR  # the predictor of rows that do not name one (CSV column ``model``)

    def markdown(self, provenance: str) -> str:
        out = [f"# {self.title}", ""]
        if self.note:
            out += [self.note, ""]
        out.append("| " + " | ".join(self.header) + " |")
        out.append("|" + "|".join("---" for _ in self.header) + "|")
        for r in self.rows:
            out.append("| " + " | ".join(r) + " |")
        out += ["", f"_{provenance}_", ""]
        return "\n".join(out)

    def tex(self, provenance: str) -> str:
        cols = "l" * 2 if self.header[0] == "Dataset" and self.header[1] in ("Method", "Predictor") else "l"
        spec = cols + "c" * (len(self.header) - len(cols))
        lines = [f"% {self.title}", f"% {provenance}", "\\begin{table}[t]", "\\centering",
                 f"\\caption{{{_tex(self.title)}}}", f"\\begin{{tabular}}{{{spec}}}", "\\toprule"]
        if self.tex_header:
            lines.append(self.tex_header)
        lines.append(" & ".join(_tex(h) for h in self.header) + " \\\\")
        lines.append("\\midrule")
        for r in self.rows:
            lines.append(" & ".join(_tex(c) for c in r) + " \\\\")
        lines += ["\\bottomrule", "\\end{tabular}", "\\end{table}", ""]
        return "\n".join(lines)

    def csv(self) -> str:
        buf = io.StringIO()
        w = csv.DictWriter(buf, fieldnames=list(CSV_FIELDS), lineterminator="\n")
        w.writeheader()
        for r in self.csv_rows:
            w.writerow({**{k: r.get(k, "") for k in CSV_FIELDS}, "model": r.get("model", self.model)})
        return buf.getvalue()


def _tex(s: str) -> str:
    s = str(s)
    for a, b in (("\\", "\\textbackslash{}"), ("&", "\\&"), ("%", "\\%"), ("_", "\\_"), ("#", "\\#")):
        s = s.replace(a, b)
    return s.replace("±", "$\\pm$").replace("→", "$\\rightarrow$").replace(MISSING, "--")


def _csv_row(facts: Facts, table: str, dataset: str, defense: str, train_attack: str, test_attack: str, metric: str,
             kind: str, st: Stat) -> dict[str, Any]:
    return {"table": table, "dataset": dataset, "method": facts.label(defense), "defense": defense,
            "train_attack": train_attack, "test_attack": test_attack, "metric": metric, "kind": kind,
            "n_seeds": st.n, "mean": fmt_csv(st.mean), "std": fmt_csv(st.std)}


# ---------------------------------------------------------------------------------------------
# The tables

def table1(data: ReportData) -> Table:
    """The original model of every predictor in the store (rows per predictor and dataset, as the
    paper's LaneGCN and Trajectron++ rows)."""
    header = ["Dataset", "Predictor"] + [f"{METRIC_HEAD[a]} (benign / attack)" for a in ATTACKS3]
    rows, csv_rows = [], []
    per_model = {data.model: data, **data.other_models}
    for model in sorted(per_model, key=lambda m: (m != DEFAULT_PREDICTOR, m)):
        d = per_model[model]
        for ds in d.datasets:
            row = [ds, predictor_label(model)]
            for a in ATTACKS3:
                m = S.TABLE_METRIC[a]
                b = cell(d, ds, "original", S.table_benign_metric(a))
                v = cell(d, ds, "original", S.table_value_metric(a))
                row.append(f"{b.text()} / {v.text()}")
                csv_rows.append({**_csv_row(d.facts, "table1", ds, "original", "none", a, m, "benign", b), "model": model})
                csv_rows.append({**_csv_row(d.facts, "table1", ds, "original", "none", a, m, "attack", v), "model": model})
            rows.append(row)
    return Table("table1", "Table 1: the original model of each predictor, benign / under attack (metres)", header,
                 rows, csv_rows,
                 note=f"Each cell: benign / attacked, on the same attacked scenarios, {MISSING} = not in the store.")


MITIGATION_COLUMNS = (("mitigation_attacked", "Mitigation, attacked (%)"), ("mitigation_added", "Mitigation, added (%)"))


def mitigations(data: ReportData, ds: str, defense: str) -> dict[str, Stat]:
    """A defense's mitigation vs Original, per seed then over seeds, two ways: on the attacked
    metric (the paper's: 1 - robust error / Original's, robust error = the mean of the three attack
    cells) and on the added error (1 - (attacked - benign) / Original's), which a benign bias cannot
    pass."""
    def robust(d: str) -> dict[int, float | None]:
        cols = [per_seed(data, ds, d, table2_metric(a)) for a in ATTACKS3]
        return {s: None if any(c[s] is None for c in cols) else float(sum(c[s] for c in cols) / 3)
                for s in data.seeds(ds)}

    def mit(mine: dict[int, float | None], orig: dict[int, float | None]) -> Stat:
        return Stat.of(None if v is None or orig.get(s) in (None, 0.0) else 100.0 * (1.0 - v / orig[s])
                       for s, v in mine.items())

    added = {d: {s: added_point(data, ds, d, s) for s in data.seeds(ds)} for d in (defense, "original")}
    return {"mitigation_attacked": mit(robust(defense), robust("original")),
            "mitigation_added": mit(added[defense], added["original"])}


def table2(data: ReportData) -> Table:
    """Defenses x attacks; for a dataset the paper reports (its Table 2: ApolloScape, Argoverse 1
    and 2), the paper's own numbers in clearly labelled reference columns beside ours."""
    cols = [("ade", "ADE attack"), ("lateral", "Lat. attack"), ("longitudinal", "Lon. attack"), ("benign", "Benign")]
    paper = load_paper_tables()
    paper_t2 = paper[paper["table"] == "table2"]
    reported = {ds for ds in data.datasets if (paper_t2["dataset"] == ds).any()}
    multi = len(data.datasets) > 1
    header = ["Method"]
    for ds in data.datasets:
        header += [f"{ds}: {h}" if multi else h for _, h in (*cols, *MITIGATION_COLUMNS)]
        header += [f"{ds}: Paper, {h}" if multi else f"Paper, {h}" for _, h in cols] if ds in reported else []
    tex_header = " & " + " & ".join(f"\\multicolumn{{{10 if ds in reported else 6}}}{{c}}{{{_tex(ds)}}}"
                                     for ds in data.datasets) + " \\\\"
    rows, csv_rows = [], []
    facts = data.facts
    for d in table2_rows(data):
        row = [facts.label(d)]
        for ds in data.datasets:
            for c, _ in cols:
                st = cell(data, ds, d, table2_metric(c))
                row.append(st.text())
                metric = "ade" if c == "benign" else S.TABLE_METRIC[c]
                csv_rows.append(_csv_row(facts, "table2", ds, d, "mean" if facts.uses_train_attack(d) else "none",
                                         "none" if c == "benign" else c, metric, "value", st))
            mits = mitigations(data, ds, d) if d != "original" else {}
            for key, _ in MITIGATION_COLUMNS:
                row.append(mits[key].text(1) if mits else "(reference)")
                if mits:
                    csv_rows.append(_csv_row(facts, "table2", ds, d, "mean" if facts.uses_train_attack(d) else "none",
                                             "robust", key, "pct", mits[key]))
            if ds in reported:
                mine = paper_t2[(paper_t2["dataset"] == ds) & (paper_t2["method"] == facts.label(d))]
                for c, _ in cols:
                    v = mine[mine["test_attack"] == ("none" if c == "benign" else c)]["value"]
                    row.append(f"{float(v.iloc[0]):.2f}" if len(v) else "not reported")
        rows.append(row)
    paper_note = (" Paper: the SSAT paper's own Table 2 numbers for the same dataset, as printed (its split, "
                  "model and attack, not a result of this code), for comparison only." if reported else "")
    return Table("table2", "Table 2: defenses under the three attacks and on benign data (metres)", header, rows,
                 csv_rows, tex_header=tex_header,
                 note=("ADE attack: ADE; Lat. attack: lateral deviation to the right; Lon. attack: longitudinal "
                       "deviation forward; Benign: ADE on the test split. Defenses trained under an attack: mean "
                       "over the three train attacks. Mitigation vs Original, two ways, per seed then over seeds: "
                       "attacked = 1 - the mean of the three attack cells / Original's (the paper's); added = 1 - the "
                       "added error (attacked minus benign on the same scenarios) / Original's, which a benign bias "
                       f"cannot pass. {MISSING} = not in the store." + paper_note))


def table_at(data: ReportData, name: str) -> Table:
    ta = AT_TABLES[name]
    header = ["Dataset", "Method"] + [ATTACK_HEAD[a] for a in ATTACKS3]
    rows, csv_rows = [], []
    facts = data.facts
    for ds in data.datasets:
        for d in facts.at_rows(paper_rows(data)):
            row = [ds, facts.label(d)]
            for a in ATTACKS3:
                metric = S.table_value_metric(a)
                before = cell(data, ds, facts.without_at(d), metric)
                after = cell(data, ds, d, metric, train_attack=ta)
                row.append(f"{before.text()} → {after.text()}")
                csv_rows.append(_csv_row(facts, name, ds, d, ta, a, S.TABLE_METRIC[a], "without_at", before))
                csv_rows.append(_csv_row(facts, name, ds, d, ta, a, S.TABLE_METRIC[a], "with_at", after))
            rows.append(row)
    n = int(name[-1])
    return Table(name, f"Table {n}: adversarial training under the {ta} attack, without AT → with AT (metres)",
                 header, rows, csv_rows,
                 note=("Without AT: the defense's own benign model (`original` for Standard AT, the shared benign "
                       f"AAE model `ssat-benign` for SSAT and Unsup-SSAT). {MISSING} = not in the store."))


def paper_rows(data: ReportData) -> list[str]:
    """The defenses a table has rows for: the paper's (shown even when not in the store, as —) and
    every other defense in the store, in :meth:`Facts.order`."""

    builtin = [n for n in DEFENSES.names() if DEFENSES.get(n).paper_order is not None]
    present = [d for ds in data.datasets for d in data.defenses(ds)]
    return data.facts.order(builtin + present)


def table2_rows(data: ReportData) -> list[str]:
    return [d for d in paper_rows(data) if data.facts.of(d)["in_table2"]]


def _span(values: list[float]) -> str:
    vals = sorted({int(v) for v in values if v is not None and v == v})
    if not vals:
        return "?"
    return str(vals[0]) if vals[0] == vals[-1] else f"{vals[0]}-{vals[-1]}"


def threat_model_note(data: ReportData) -> str:
    """What every table states about its numbers: the evaluation setting, where the limits come
    from, and per attack how many scenarios were attacked and how many left out because their benign
    trace already breaks the limits. Empty for runs made before these were logged (their tables
    rebuild byte for byte)."""
    from trajrobust.settings import SETTING_TITLES

    cols = data.cells.columns
    if not any(str(c).endswith("/scenarios_unattacked") for c in cols):
        return ""
    parts = []
    for a in ATTACKS3:
        n = data._scoped(S.attack_metric(a, "scenarios"))
        left = data._scoped(S.attack_metric(a, "scenarios_unattacked"))
        over = data._scoped(S.attack_metric(a, "scenarios_over_limits"))
        if n in cols:
            parts.append(f"{a} {_span(list(data.cells[n]))} attacked ({_span(list(data.cells.get(over, [])))} of the "
                         f"test split over the limits, {_span(list(data.cells.get(left, [])))} of them left out)")
    sources = sorted({str(v) for v in data.cells.get("limits_source", pd.Series(dtype=str)).dropna()})
    rules = sorted({str(v) for v in data.cells.get("over_limits", pd.Series(dtype=str)).dropna()})
    rule = "strict" if data.setting == "paper" else "/".join(rules) or "?"
    return (f"Setting: {SETTING_TITLES.get(data.setting, data.setting)}; benign traces over the limits: "
            f"{rule}. Limits: {'; '.join(sources) or 'not logged'}. Scenarios per cell: {'; '.join(parts)}.")
