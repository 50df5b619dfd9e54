"""``bench tables``: every output of a report, written from the store or an export only.

Writes ``DIR/table1..table5`` as ``.md``, ``.tex`` and ``.csv``, ``DIR/meta.json`` (provenance:
commits, preset, seeds, date, wall times, versions), ``DIR/paper_reference.md`` (the paper's own
numbers, labelled, never mixed into ours), the figures, the leaderboard, the worst-scenario
pictures, the audit report, the certified bounds, the transfer table and the claims.
:data:`WRITERS` is the one list of them: a new output is one ``(name, fn(report) -> paths)`` entry
there.
"""

from __future__ import annotations

import functools
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

from trajrobust.io import atomic_write_json, atomic_write_text, staged_output
from trajrobust.report import (audit_report, certified_table, claims, figures, leaderboard, site, transfer_table,
                               worst_scenario)
from trajrobust.report.data import AT_TABLES, DEFAULT_PREDICTOR, ReportData
from trajrobust.report.load import load_report_data, models_in
from trajrobust.report.paper import paper_reference_markdown
from trajrobust.report.planning_table import table_planning
from trajrobust.report.stats import BOOTSTRAP_SEED
from trajrobust.report.tables import Table, table1, table2, table_at, threat_model_note
from trajrobust.settings import scoped
from trajrobust.store.export_write import write_export


def all_tables(data: ReportData) -> list[Table]:
    tables = [table1(data), table2(data)] + [table_at(data, n) for n in AT_TABLES] + [table_planning(data)]
    note = threat_model_note(data)
    for t in tables:
        t.model = data.model
        if note:
            t.note = f"{t.note} {note}".strip()
    return tables


# ---------------------------------------------------------------------------------------------
# Everything

class ProvenanceError(ValueError):
    """Tables that would not say truthfully which code made them."""


def check_provenance(prov: dict[str, Any], *, allow_dirty: bool, allow_mixed: bool) -> None:
    """Refuse cells or tables code with uncommitted changes, and cells from several commits,
    unless allowed (then every provenance line says so)."""
    tables_dirty = prov.get("tables_code", {}).get("git_dirty") == "true"
    if (prov["git_dirty"] or tables_dirty) and not allow_dirty:
        what = " and ".join(w for w, d in (("cells in the store", prov["git_dirty"]), ("the tables code (this checkout)", tables_dirty)) if d)
        raise ProvenanceError(f"{what}: made by uncommitted code; commit first, or pass --allow-dirty "
                              "(the tables then say 'uncommitted changes')")
    if len(prov["commits"]) > 1 and not allow_mixed:
        raise ProvenanceError(f"the cells come from {len(prov['commits'])} commits ({', '.join(c[:10] for c in prov['commits'])}): "
                              "rerun them at one commit, or pass --allow-mixed (the tables then list every commit)")


@dataclass
class Report:
    """What every writer gets: the data, the folder it writes into, the provenance line, and the
    leaderboard entries (built once, on first use: several outputs read them)."""

    data: ReportData
    out: Path
    line: str
    bootstrap: int

    @functools.cached_property
    def entries(self) -> list[dict[str, Any]]:
        return leaderboard.build_entries(self.data, bootstrap=self.bootstrap)


def _write_text(out: Path, files: list[tuple[str, str]]) -> list[Path]:
    for name, text in files:
        atomic_write_text(out / name, text)
    return [out / name for name, _ in files]


def write_tables(r: Report) -> list[Path]:
    return _write_text(r.out, [(f"{t.name}.{ext}", text) for t in all_tables(r.data)
                               for ext, text in (("md", t.markdown(r.line)), ("tex", t.tex(r.line)), ("csv", t.csv()))])


def write_paper_reference(r: Report) -> list[Path]:
    return _write_text(r.out, [("paper_reference.md", paper_reference_markdown())])


def write_page(r: Report) -> list[Path]:
    """``leaderboard.html``: the leaderboard site (``bench leaderboard --site``) of this output's own
    cards, the one leaderboard page (the smoke preset's fixtures are labelled). The pictures stay
    beside the cards (``leaderboard/<dataset>/<preset>/<defense>.png``) instead of inside the page
    (a megabyte more per results folder); ``bench leaderboard --site`` embeds them. The cards are
    this run's own, so they are shown even where their seeds differ (a matrix still running); the
    site's comparability check is for cards gathered from elsewhere."""
    if not r.entries:
        return []
    # without the pictures, and without bench verify's records: the page is rebuilt from the export
    # alone (the published site, bench leaderboard --site, shows them)
    cards = [{k: v for k, v in c.items() if k not in ("_figure", "_verified")}
             for c in site.load_cards(r.out, check=False)]
    return _write_text(r.out, [("leaderboard.html", site.render_site(cards, provenance=r.line))])


def write_claims(r: Report) -> list[Path]:
    rows = claims.build_claims(r.data, resamples=max(r.bootstrap, 1))
    return _write_text(r.out, [("claims.md", claims.render_markdown(rows, r.line)), ("claims.csv", claims.render_csv(rows))])


#: Every output of ``bench tables``, in the order written: ``(name, fn(report) -> paths written)``.
#: A new table or figure is one entry here (and, per evaluation setting, one in SETTING_WRITERS).
WRITERS: list[tuple[str, Callable[[Report], list[Path]]]] = [
    ("tables", write_tables),
    ("paper_reference", write_paper_reference),
    ("figures", lambda r: figures.write_figures(r.data, r.out)),
    ("leaderboard", lambda r: leaderboard.write_leaderboard(r.entries, r.out, r.line)),
    ("worst_scenarios", lambda r: worst_scenario.write_worst_figures(r.data, r.entries, r.out)),
    ("leaderboard_page", lambda r: write_page(r)),
    ("audit", lambda r: audit_report.write_audit_report(r.data, r.entries, r.out, r.line)),
    ("certified", lambda r: certified_table.write_certified_report(r.data, r.out, r.line)),
    ("transfer", lambda r: transfer_table.write_transfer_table(r.data, r.out, r.line)),
    ("claims", write_claims),
]
#: What each further evaluation setting gets, in its own subfolder
SETTING_WRITERS: list[tuple[str, Callable[[Report], list[Path]]]] = [("tables", write_tables), ("claims", write_claims)]


def write_setting(data: ReportData, out: Path, line: str, bootstrap: int) -> list[Path]:
    """Tables 1-5, the planning table and the claims of one evaluation setting into ``out``."""
    out.mkdir(parents=True, exist_ok=True)
    r = Report(data, out, line, bootstrap)
    return [p for _, fn in SETTING_WRITERS for p in fn(r)]


def write_all(out_dir: str | Path, *, tracking_uri: str | None = None, datasets: list[str] | None = None,
              preset: str | None = None, bootstrap: int = 1000, source: Any = None,
              where: dict[str, str] | None = None, allow_dirty: bool = False, allow_mixed: bool = False,
              export_runs: bool = False, force: bool = False, model: str = DEFAULT_PREDICTOR,
              ship_weights: list[int] | str | None = None, exclude_runs: list[str] | None = None) -> list[Path]:
    """Write the tables, figures, leaderboard, claims, reference tables and meta.json; returns the
    paths. ``source`` (default: the store at ``tracking_uri``) may be a committed run export;
    ``export_runs`` also writes ``out_dir/runs/`` (:mod:`trajrobust.store.source`), ``ship_weights``
    (seeds) ``out_dir/weights/`` (:func:`write_weights`). The folder
    is replaced whole, in one step, when every file is written."""
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise ValueError(f"--out {out}: is a file, not a folder")
    if out.is_dir() and any(out.iterdir()) and not (out / "meta.json").exists() and not force:
        raise ValueError(f"--out {out}: not empty and not an earlier bench tables output (no meta.json); "
                         f"its files could be replaced: choose another folder or pass --force")
    data = load_report_data(tracking_uri, datasets, preset, source=source, where=where, model=model,
                            exclude_runs=exclude_runs)
    # Table 1 has a row per predictor: the other predictors' original cells of the same preset
    for other in models_in(data.source.cells(datasets)):
        if other != model:
            try:
                data.other_models[other] = load_report_data(tracking_uri, datasets, data.preset, source=data.source,
                                                            where=where, model=other, exclude_runs=exclude_runs)
            except ValueError:  # no finished cell of that predictor under this preset
                continue
    prov = data.provenance()
    prov["model"] = model
    check_provenance(prov, allow_dirty=allow_dirty, allow_mixed=allow_mixed)
    prov["bootstrap"] = {"resamples": int(bootstrap), "levels": "seeds, then scenarios within each seed",
                         "seed": BOOTSTRAP_SEED, "interval": "95 % percentile"}
    prov["where"] = dict(where or {})
    line = data.provenance_line(prov)
    # everything goes to a staging folder that replaces ``out`` whole at the end: a kill leaves the
    # previous output complete, and the earlier run's files this one no longer writes are gone
    with staged_output(out, keep=_not_ours(out, export_runs, ship_weights is not None)) as stage:
        written = _write_outputs(data, stage, prov, line, bootstrap, export_runs)
        if ship_weights is not None:
            written += write_weights(data, stage / "weights", ship_weights)
    return [out / p.relative_to(stage) for p in written]


def write_weights(data: ReportData, folder: Path, seeds: list[int] | str) -> list[Path]:
    """``folder/<model key>.safetensors``: the trained weights of the report's cells of ``seeds``
    (``"all"``: every cell's), from the store (each is the file whose SHA-256 the cards give)."""
    seeds = sorted({int(s) for s in data.cells["seed"]}) if seeds == "all" else seeds
    cells = data.cells[data.cells["seed"].astype(int).isin(seeds)]
    if cells.empty:
        raise ValueError(f"--ship-weights {','.join(map(str, seeds[:10]))}: no cell of those seeds in this report")
    folder.mkdir(parents=True, exist_ok=True)
    written = []
    for r in cells.sort_values("model_key").to_dict("records"):
        blob = data.source.weights_bytes(str(r["model_key"]))
        if blob is None:
            raise ValueError(f"cell {r['defense']}/{r['train_attack']}/seed{r['seed']} (run {r['run_id']}): neither the "
                             f"store nor the cache ($TRAJROBUST_CACHE) holds the weights of its model {r['model_key']} "
                             "(--ship-weights reads a store, not an export)")
        path = folder / f"{r['model_key']}.safetensors"
        path.write_bytes(blob)
        written.append(path)
    return written


def _not_ours(out: Path, export_runs: bool, ship_weights: bool = False) -> Any:
    """Which of ``out``'s files a rewrite keeps: those an earlier ``bench tables`` did not write (its
    meta.json lists them; a README or a script's table beside them stays), and ``runs/`` unless
    this run writes a new export."""
    meta = out / "meta.json"
    ours: set[str] = set()
    if meta.is_file():
        try:
            files = json.loads(meta.read_text()).get("files", [])
        except (json.JSONDecodeError, AttributeError) as exc:
            raise ValueError(f"{meta}: not the meta.json of a bench tables output ({exc}); "
                             "move it away or choose another --out") from None
        if not isinstance(files, list) or not all(isinstance(f, str) for f in files):
            raise ValueError(f"{meta}: 'files' is not a list of paths; move it away or choose another --out")
        ours = set(files)
    fresh = {"runs"} if export_runs else set()
    fresh |= {"weights"} if ship_weights else set()
    return lambda rel: rel not in ours and rel.split("/", 1)[0] not in fresh


def _write_outputs(data: ReportData, out: Path, prov: dict[str, Any], line: str, bootstrap: int,
                   export_runs: bool) -> list[Path]:
    r = Report(data, out, line, bootstrap)
    written = [p for _, fn in WRITERS for p in fn(r)]
    for setting in data.settings()[1:]:  # the other evaluation settings: their tables and claims
        written += write_setting(data.for_setting(setting), out / setting, line, bootstrap)
    if export_runs:
        shown = {ds: data.facts.order(data.defenses(ds)) for ds in data.datasets}
        pairs = figures.fig2_runs(data) + worst_scenario.worst_runs(data, shown)
        # the other settings' arrays of the same runs and attacks, so an export shows both settings
        pairs += [(run, scoped(a, s)) for s in data.settings()[1:] for run, a in pairs]
        written += write_export(data, out / "runs", pairs)
    prov["files"] = sorted(str(p.relative_to(out)) for p in written if p.parent.name != "runs") + ["meta.json"]
    atomic_write_json(out / "meta.json", prov)
    written.append(out / "meta.json")
    return written
