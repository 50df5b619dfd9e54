"""The leaderboard as a static site: one self-contained ``index.html`` built from the model cards.

No CDN and no network: the cards are embedded as JSON (with ``<``, ``>`` and ``&`` escaped, so no
string in a card can close the script element) and rendered by a small inline script that only
ever assigns ``textContent``, so a plugin named ``<script>`` shows as text. Every dataset and
preset gets a table, sortable by any column (click its header; again to reverse) and filterable
by name; clicking a row opens its card (run ids included). Open it from disk, or publish the folder as it is (for example on GitHub Pages).
"""

from __future__ import annotations

import base64
import json
import os
import re
import urllib.parse
from pathlib import Path
from typing import Any

from trajrobust.io import atomic_write_text, staged_output
from trajrobust.registry import DEFAULT_PREDICTOR
from trajrobust.report.cards import MAX_PICTURE_BYTES, entry_model, incomparable, read_card, read_regular

COLUMNS = [  # (key in the row object, header, numeric)
    ("rank", "Rank", True), ("name", "Defense", False), ("worst", "Worst-case robust error (m)", True),
    ("flag", "Masking flag", False), ("robust", "Robust error (m)", True), ("ci", "95% CI", False),
    ("added", "Added error (m)", True), ("ade", "ADE atk (m)", True), ("lat", "Lat atk (m)", True),
    ("lon", "Lon atk (m)", True), ("benign", "Benign ADE (m)", True), ("seeds", "Seeds", True),
    ("source", "Source", False),
]


PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_RUN_ID = re.compile(r"^[0-9a-f]{32}$")
_EXPERIMENT_ID = re.compile(r"^[0-9]+$")


def card_paths(folder: str | Path) -> list[Path]:
    """Every ``leaderboard/<dataset>/<preset>/<defense>.json`` under ``folder`` (sorted by path)."""
    folder = Path(folder)
    paths = sorted(folder.glob("**/leaderboard/*/*/*.json")) or sorted(folder.glob("*/*/*.json"))
    if not paths:
        raise FileNotFoundError(f"{folder}: no leaderboard cards (leaderboard/<dataset>/<preset>/<defense>.json) here")
    for p in paths:  # a symlinked folder on the way would publish cards from outside ``folder``
        for parent in p.relative_to(folder).parents:
            if parent != Path(".") and (folder / parent).is_symlink():
                raise ValueError(f"{folder / parent}: a symlinked folder among the cards; the site reads only "
                                 f"files inside {folder}")
    return paths


def load_cards(folder: str | Path) -> list[dict[str, Any]]:
    """The cards under ``folder`` (:func:`card_paths`), each with its picture's bytes, base64, under
    ``_figure`` where a ``<defense>.png`` lies beside it (the site embeds it; not part of the card)."""
    cards = []
    for p in card_paths(folder):
        card = read_card(p)  # a regular file, finite JSON, the schema: one line naming the file
        png = p.with_suffix(".png")
        if png.is_symlink() or png.exists():
            # never through a link: a picture linked to a file outside the folder would be published
            blob = read_regular(png, MAX_PICTURE_BYTES, "picture")
            if not blob.startswith(PNG_SIGNATURE):
                raise ValueError(f"{png}: not a PNG file (the site embeds only PNG pictures)")
            card["_figure"] = base64.b64encode(blob).decode("ascii")
        card["_path"] = str(p)  # for errors below; not part of the card
        cards.append(card)
    check_groups(cards)
    for c in cards:
        c.pop("_path")
    return cards


def check_groups(cards: list[dict[str, Any]]) -> None:
    """Cards ranked together (one dataset, preset and predictor) must measure the same thing, as
    ``bench leaderboard --add`` demands: checked again when the site is built, so a card edited or
    copied in by hand cannot sit in a ranking it would not have been admitted to."""
    first: dict[tuple[str, str, str], dict[str, Any]] = {}
    for c in cards:
        key = (str(c.get("dataset")), str(c.get("preset")), entry_model(c))
        ref = first.setdefault(key, c)
        differ = incomparable(c, ref) if c is not ref else []
        if differ:
            raise ValueError(f"{c.get('_path')}: not comparable with {ref.get('_path')} ({', '.join(differ)} differ): "
                             f"cards of one leaderboard must share the threat model, seeds and audit")
    groups: dict[tuple[str, str, str], list[dict[str, Any]]] = {}
    for c in cards:
        groups.setdefault((str(c.get("dataset")), str(c.get("preset")), entry_model(c)), []).append(c)
    for key, group in groups.items():  # a hand-edited rank: two rank 1s, or a gap
        ranks = sorted(c.get("rank") for c in group)
        if ranks != list(range(1, len(group) + 1)):
            raise ValueError(f"{group[0].get('_path')}: the ranks of {'/'.join(key)} are {ranks}, not 1..{len(group)}: "
                             "a card was edited or copied in by hand; rebuild them with bench tables or --add")


def mlflow_base(url: str | None) -> str | None:
    """The tracking server's web address for run links: ``--mlflow-url``, else ``MLFLOW_TRACKING_URI``
    when that is an http(s) server, else none (a sqlite store has no pages to link to)."""
    explicit = url is not None  # a given --mlflow-url must be a server; the environment's may be a store
    url = url if explicit else (os.environ.get("MLFLOW_TRACKING_URI") or "")
    if not url:
        if explicit:
            raise ValueError("--mlflow-url '': run links need an http(s) address of an MLflow server")
        return None
    parsed = urllib.parse.urlparse(url)
    if parsed.scheme not in ("http", "https") or not parsed.netloc:
        if not explicit and (url.startswith(("sqlite:", "file:", "/")) or "://" not in url):
            return None
        raise ValueError(f"--mlflow-url {url!r}: run links need an http(s) address of an MLflow server "
                         f"(e.g. http://127.0.0.1:5000)")
    return url.rstrip("/")


def run_links(card: dict[str, Any], base: str | None) -> list[dict[str, str]]:
    """``[{"run": id, "href": url}]`` for the card's runs on the server at ``base`` (ids checked)."""
    meta = card.get("card") or {}
    exp = str(meta.get("experiment_id") or "")
    if base is None or not _EXPERIMENT_ID.match(exp):
        return []
    return [{"run": r, "href": f"{base}/#/experiments/{exp}/runs/{r}"}
            for r in map(str, meta.get("run_ids", [])) if _RUN_ID.match(r)]


def _row(card: dict[str, Any]) -> dict[str, Any]:
    m, au, re = card.get("metrics", {}), card.get("audit"), card.get("robust_error", {})
    ci = re.get("ci95")
    return {"rank": card.get("rank"), "name": card.get("name"), "worst": au["worst_case_robust_error"] if au else None,
            "flag": ("FLAGGED" if au["flagged"] else "no") if au else "",
            "robust": re.get("mean"), "ci": f"[{ci[0]:.2f}, {ci[1]:.2f}]" if ci else "",
            "added": card.get("added_error", {}).get("mean"), "ade": m.get("ade_attack", {}).get("mean"),
            "lat": m.get("lateral_attack", {}).get("mean"), "lon": m.get("longitudinal_attack", {}).get("mean"),
            "benign": m.get("benign_ade", {}).get("mean"), "seeds": len(card.get("seeds", [])),
            "source": (card.get("card") or {}).get("source", ""), "ranked_by": card.get("ranked_by", ""),
            "runs": (card.get("card") or {}).get("run_ids", [])}


def _script_json(value: Any) -> str:
    """JSON that is safe inside ``<script type="application/json">``: no ``<``, ``>`` or ``&``."""
    return (json.dumps(value, sort_keys=True, allow_nan=False).replace("<", "\\u003c").replace(">", "\\u003e")
            .replace("&", "\\u0026"))


_CSS = """
body{font-family:system-ui,sans-serif;margin:2em;color:#222}
table{border-collapse:collapse;margin:.5em 0 2em}
th,td{border:1px solid #ccc;padding:.3em .55em;text-align:right;font-size:.92em}
th{background:#f3f3f3;cursor:pointer;user-select:none}
th.asc::after{content:" \\25B2"}th.desc::after{content:" \\25BC"}
td.text,th.text{text-align:left}
tr.entry:hover td{background:#f7fbff}
tr.card td{background:#fcfcfc;text-align:left}
pre{white-space:pre-wrap;max-height:28em;overflow:auto;margin:0;font-size:.85em}
p.note{max-width:62em;color:#555;font-size:.9em}
input#filter{padding:.3em;width:18em}
"""

_JS = """
"use strict";
const DATA = JSON.parse(document.getElementById("cards").textContent);
const COLUMNS = JSON.parse(document.getElementById("columns").textContent);
const state = {};
function fmt(v, numeric) {
  if (v === null || v === undefined || v === "") return "\\u2014";
  return numeric && typeof v === "number" && !Number.isInteger(v) ? v.toFixed(2) : String(v);
}
function compare(a, b, numeric, dir) {  // missing values last in either direction
  const na = a === null || a === undefined || a === "", nb = b === null || b === undefined || b === "";
  if (na || nb) return na === nb ? 0 : (na ? 1 : -1);
  return (numeric ? a - b : String(a).localeCompare(String(b))) * dir;
}
function render(group) {
  const s = state[group.id];
  const tbody = document.getElementById("body-" + group.id);
  tbody.textContent = "";
  const needle = document.getElementById("filter").value.trim().toLowerCase();
  let rows = group.entries.filter(e => !needle || String(e.row.name).toLowerCase().includes(needle)
                                    || String(e.card.defense).toLowerCase().includes(needle));
  if (s.key !== null) {
    const numeric = COLUMNS.find(c => c[0] === s.key)[2];
    rows = rows.slice().sort((x, y) => compare(x.row[s.key], y.row[s.key], numeric, s.dir));
  }
  for (const e of rows) {
    const tr = document.createElement("tr");
    tr.className = "entry";
    tr.dataset.defense = e.card.defense;
    for (const [key, , numeric] of COLUMNS) {
      const td = document.createElement("td");
      if (!numeric) td.className = "text";
      td.textContent = fmt(e.row[key], numeric);
      tr.appendChild(td);
    }
    const detail = document.createElement("tr");
    detail.className = "card";
    detail.hidden = true;
    const td = document.createElement("td");
    td.colSpan = COLUMNS.length;
    if (e.figure) {
      const fig = document.createElement("figure");
      const img = document.createElement("img");
      img.src = "data:image/png;base64," + e.figure;
      img.alt = "worst attacked scenario of " + e.card.name;
      img.style.maxWidth = "26em";
      const cap = document.createElement("figcaption");
      const w = e.card.worst_scenario || {};
      cap.textContent = "The exported scenario this defense is hurt most by: " + w.scenario_id + " under the "
        + w.attack + " attack (+" + Number(w.added_ade_m).toFixed(2) + " m ADE, worst of " + w.among + ").";
      fig.appendChild(img);
      fig.appendChild(cap);
      td.appendChild(fig);
    }
    if (e.links.length) {
      const p = document.createElement("p");
      p.className = "runs";
      p.textContent = "MLflow runs: ";
      for (const l of e.links) {
        const a = document.createElement("a");
        a.href = l.href;
        a.textContent = l.run.slice(0, 8);
        a.title = l.run;
        p.appendChild(a);
        p.appendChild(document.createTextNode(" "));
      }
      td.appendChild(p);
    }
    const pre = document.createElement("pre");
    pre.textContent = JSON.stringify(e.card, null, 1);
    td.appendChild(pre);
    detail.appendChild(td);
    tr.addEventListener("click", () => { detail.hidden = !detail.hidden; });
    tbody.appendChild(tr);
    tbody.appendChild(detail);
  }
  document.querySelectorAll("#table-" + group.id + " th").forEach(th => {
    th.classList.remove("asc", "desc");
    if (th.dataset.key === s.key) th.classList.add(s.dir > 0 ? "asc" : "desc");
  });
  document.getElementById("count-" + group.id).textContent = rows.length + " of " + group.entries.length + " entries";
}
function build() {
  const root = document.getElementById("groups");
  for (const group of DATA) {
    state[group.id] = {key: null, dir: 1};
    const h2 = document.createElement("h2");
    h2.textContent = group.dataset + " (preset " + group.preset + ", predictor " + group.model + ")" +
      (group.fixture ? ": CI fixture, not a result" : "");
    const note = document.createElement("p");
    note.className = "note";
    note.textContent = "Ranked by " + (group.entries[0] ? group.entries[0].row.ranked_by : "") + ". ";
    const count = document.createElement("span");
    count.id = "count-" + group.id;
    note.appendChild(count);
    const table = document.createElement("table");
    table.id = "table-" + group.id;
    const thead = document.createElement("thead");
    const tr = document.createElement("tr");
    for (const [key, header, numeric] of COLUMNS) {
      const th = document.createElement("th");
      th.textContent = header;
      th.dataset.key = key;
      if (!numeric) th.className = "text";
      th.addEventListener("click", () => {
        const s = state[group.id];
        s.dir = s.key === key ? -s.dir : 1;
        s.key = key;
        render(group);
      });
      tr.appendChild(th);
    }
    thead.appendChild(tr);
    const tbody = document.createElement("tbody");
    tbody.id = "body-" + group.id;
    table.appendChild(thead);
    table.appendChild(tbody);
    root.appendChild(h2);
    root.appendChild(note);
    root.appendChild(table);
    render(group);
  }
  document.getElementById("filter").addEventListener("input", () => DATA.forEach(render));
}
build();
"""


#: presets whose cards are CI fixtures (seconds of training, benign errors of metres), not results:
#: left out of the site unless asked for (``--include-fixtures``), and labelled so when shown
FIXTURE_PRESETS = ("smoke",)


def publishable(cards: list[dict[str, Any]], include_fixtures: bool = False) -> list[dict[str, Any]]:
    """The cards a published site shows: every one but the CI fixtures', unless asked for."""
    return cards if include_fixtures else [c for c in cards if not is_fixture(c.get("preset"))]


def is_fixture(preset: Any) -> bool:
    """A CI fixture's preset, with or without ``--set`` overrides (``smoke[train.epochs=2]``)."""
    return str(preset).split("[", 1)[0] in FIXTURE_PRESETS


def render_site(cards: list[dict[str, Any]], title: str = "trajrobust leaderboard", mlflow_url: str | None = None) -> str:
    """The page's HTML: one group per (dataset, preset), rows in rank order; each row's card opens
    with its worst-scenario picture (``_figure``) and links to its runs on ``mlflow_url``."""
    groups: dict[tuple[str, str], list[dict[str, Any]]] = {}
    for c in cards:  # one table per dataset, preset and predictor
        model = str(((c.get("card") or {}).get("predictor") or {}).get("name") or DEFAULT_PREDICTOR)
        groups.setdefault((str(c.get("dataset")), str(c.get("preset")), model), []).append(c)
    data = []
    for i, ((ds, preset, model), group) in enumerate(sorted(groups.items())):
        group = sorted(group, key=lambda c: (c.get("rank") is None, c.get("rank") or 0, str(c.get("defense"))))
        data.append({"id": i, "dataset": ds, "preset": preset, "model": model, "fixture": is_fixture(preset),
                     "entries": [{"row": _row(c), "card": {k: v for k, v in c.items() if k != "_figure"},
                                  "figure": c.get("_figure"), "links": run_links(c, mlflow_url)} for c in group]})
    esc = title.replace("&", "&amp;").replace("<", "&lt;").replace(">", "&gt;")
    return "\n".join([
        "<!DOCTYPE html>", '<html lang="en"><head><meta charset="utf-8">',
        '<meta name="viewport" content="width=device-width, initial-scale=1">', f"<title>{esc}</title>",
        f"<style>{_CSS}</style></head><body>", f"<h1>{esc}</h1>",
        '<p class="note">Lower is more robust. Robust error: the mean over the ADE, lateral and longitudinal '
        "attacks of the paper's Table 2 cells; worst-case robust error: the same under the audit's attack "
        "ensemble (bench audit). Click a column to sort, a row to open its model card.</p>",
        '<p><label>Filter by name: <input id="filter" type="search" placeholder="e.g. ssat"></label></p>',
        '<div id="groups"></div>',
        f'<script type="application/json" id="cards">{_script_json(data)}</script>',
        f'<script type="application/json" id="columns">{_script_json(COLUMNS)}</script>',
        f"<script>{_JS}</script>", "</body></html>", ""])


def write_site(cards: list[dict[str, Any]], out_dir: str | Path, mlflow_url: str | None = None) -> Path:
    """``out_dir/index.html`` (and nothing else: the page needs no other file; other files there stay).
    The folder is swapped whole, so a reader or a kill sees the old page or the new one."""
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise ValueError(f"--site {out}: is a file, not a folder")
    page = render_site(cards, mlflow_url=mlflow_base(mlflow_url))
    with staged_output(out, keep=lambda rel: rel != "index.html") as stage:  # a kill leaves the old page
        atomic_write_text(stage / "index.html", page)
    return out / "index.html"
