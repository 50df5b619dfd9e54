"""The leaderboard as a static site: one self-contained ``index.html`` built from the model cards.

No CDN and no network: the cards are embedded as JSON (with ``<``, ``>`` and ``&`` escaped, so no
string in a card can close the script element) and rendered by a small inline script that only
ever assigns ``textContent``, so a plugin named ``<script>`` shows as text. Every dataset and
preset gets a table, sortable by any column (click its header; again to reverse) and filterable
by name; clicking a row opens its card (run ids included). Open it from disk, or publish the folder as it is (for example on GitHub Pages).
"""

from __future__ import annotations

import html
import string
from importlib import resources

import base64
import hashlib
import json
import os
import re
import urllib.parse
from pathlib import Path
from typing import Any

from trajrobust.io import atomic_write_text, staged_output
from trajrobust.registry import DEFAULT_PREDICTOR
from trajrobust.report.certified import COLUMN_RADIUS
from trajrobust.report.leaderboard_render import certified_bound
from trajrobust.report.cards import (
    MAX_CARD_BYTES,
    MAX_PICTURE_BYTES,
    VERIFIED_SUFFIX,
    entry_model,
    incomparable,
    read_card,
    read_regular,
)

COLUMNS = [  # (key in the row object, header, numeric)
    ("rank", "Rank", True), ("name", "Defense", False), ("worst", "Worst-case robust error (m)", True),
    ("flag", "Masking flag", False), ("robust", "Robust error (m)", True), ("ci", "95% CI", False),
    ("mitigation", "Mitigation vs Original (%)", True),
    ("added", "Added error (m)", True), ("mitigation_added", "Mitigation on added error (%)", True), ("ade", "ADE atk (m)", True), ("lat", "Lat atk (m)", True),
    ("lon", "Lon atk (m)", True), ("benign", "Benign ADE (m)", True),
    # bench certify's bound of the smoothed model (trajrobust.report.certified): "inf" where not finite
    ("certified", f"Certified ADE bound, l2 r = {COLUMN_RADIUS} m (m)", True), ("seeds", "Seeds", True),
    ("source", "Source", False), ("verified", "Verified", False),
    # the SSAT paper's own numbers for the same dataset (its split, model and attack), never ours
    ("paper_robust", "Paper: robust error (m)", True), ("paper_mitigation", "Paper: mitigation (%)", True),
]


PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_RUN_ID = re.compile(r"^[0-9a-f]{32}$")
_EXPERIMENT_ID = re.compile(r"^[0-9]+$")




def card_paths(folder: str | Path) -> list[Path]:
    """Every ``leaderboard/<dataset>/<preset>/<defense>.json`` under ``folder`` (sorted by path)."""
    folder = Path(folder)
    paths = sorted(folder.glob("**/leaderboard/*/*/*.json")) or sorted(folder.glob("*/*/*.json"))
    paths = [p for p in paths if not p.name.endswith(VERIFIED_SUFFIX)]  # bench verify's records beside the cards
    if not paths:
        raise FileNotFoundError(f"{folder}: no leaderboard cards (leaderboard/<dataset>/<preset>/<defense>.json) here")
    for p in paths:  # a symlinked folder on the way would publish cards from outside ``folder``
        for parent in p.relative_to(folder).parents:
            if parent != Path(".") and (folder / parent).is_symlink():
                raise ValueError(f"{folder / parent}: a symlinked folder among the cards; the site reads only "
                                 f"files inside {folder}")
    return paths


def load_cards(folder: str | Path, check: bool = True, keep_paths: bool = False) -> list[dict[str, Any]]:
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
        verified = p.with_name(p.stem + VERIFIED_SUFFIX)
        if verified.is_symlink() or verified.exists():
            doc = read_verified(verified)
            # a record counts for the card and the export it verified, not for either edited since
            if record_holds(doc, p):
                card["_verified"] = doc
        card["_path"] = str(p)  # for errors below and the folder filter; not part of the card
        cards.append(card)
    if check:  # a published site ranks only cards that measure the same thing
        check_groups(cards)
    if not keep_paths:
        for c in cards:
            c.pop("_path")
    return cards


def record_holds(doc: dict[str, Any], card: Path) -> bool:
    """Whether a ``bench verify --record`` file still speaks for ``card``: the card's SHA-256 and its
    export's manifest's (``results/<folder>/runs/manifest.json``) are the ones it verified."""
    if doc.get("card_sha256") != hashlib.sha256(read_regular(card, MAX_CARD_BYTES, "card")).hexdigest():
        return False
    manifest = card.resolve().parents[3] / "runs" / "manifest.json" if len(card.resolve().parents) > 3 else None
    if manifest is None or not manifest.is_file():
        return False
    return doc.get("export_manifest_sha256") == hashlib.sha256(manifest.read_bytes()).hexdigest()


def results_folder_of(card_path: str | Path) -> Path:
    """``results/<folder>`` of ``results/<folder>/leaderboard/<dataset>/<preset>/<defense>.json``."""
    return Path(card_path).parents[3]


def ci_publishable(cards: list[dict[str, Any]], rebuilt: list[Path]) -> tuple[list[dict[str, Any]], list[str]]:
    """What CI publishes: cards of folders it rebuilt from their exports (``rebuilt``), each verified
    by a record that still holds; (the cards, why each other card was left out)."""
    folders = {Path(f).resolve() for f in rebuilt}
    kept, left = [], []
    for c in cards:
        folder = results_folder_of(c["_path"])
        if folder.resolve() not in folders:
            left.append(f"{c['_path']}: its folder {folder} was not rebuilt by CI")
        elif not c.get("_verified"):
            left.append(f"{c['_path']}: no verification record that holds (bench verify --record)")
        else:
            kept.append(c)
    return kept, left


def read_verified(path: Path) -> dict[str, Any]:
    """A ``bench verify --record`` file: a regular file, JSON, with its date and verifier."""
    raw = read_regular(path, MAX_CARD_BYTES, "verification record")
    try:
        doc = json.loads(raw.decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError):
        raise ValueError(f"{path}: not a JSON verification record (bench verify --record writes it)") from None
    if not (isinstance(doc, dict) and isinstance(doc.get("verified_at"), str) and isinstance(doc.get("verifier"), dict)):
        raise ValueError(f"{path}: a verification record needs 'verified_at' and 'verifier' (bench verify --record)")
    return doc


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
            "mitigation": (card.get("mitigation_pct") or {}).get("mean"),
            "paper_robust": (card.get("reported") or {}).get("robust_error"),
            "paper_mitigation": (card.get("reported") or {}).get("mitigation_pct"),
            "added": card.get("added_error", {}).get("mean"),
            "mitigation_added": (card.get("mitigation_added_pct") or {}).get("mean"), "ade": m.get("ade_attack", {}).get("mean"),
            "lat": m.get("lateral_attack", {}).get("mean"), "lon": m.get("longitudinal_attack", {}).get("mean"),
            "benign": m.get("benign_ade", {}).get("mean"), "certified": certified_bound(card),
            "seeds": len(card.get("seeds", [])),
            "source": (card.get("card") or {}).get("source", ""), "ranked_by": card.get("ranked_by", ""),
            "runs": (card.get("card") or {}).get("run_ids", []),
            # bench verify --record: re-run by a verifier (its date and commit), or never
            "verified": (f"yes, {card['_verified']['verified_at'][:10]} at "
                         f"{str(card['_verified']['verifier'].get('trajrobust_commit') or '?')[:10]} on "
                         f"{card['_verified']['verifier'].get('machine') or '?'} "
                         f"({card['_verified'].get('scenarios_per_attack', '?')} scenarios per attack)"
                         if card.get("_verified") else "no")}


def _script_json(value: Any) -> str:
    """JSON that is safe inside ``<script type="application/json">``: no ``<``, ``>`` or ``&``."""
    return (json.dumps(value, sort_keys=True, allow_nan=False).replace("<", "\\u003c").replace(">", "\\u003e")
            .replace("&", "\\u0026"))


def template(name: str) -> str:
    """A file of ``trajrobust/report/templates/`` (the page's HTML, CSS and JS live there, not in code)."""
    return (resources.files("trajrobust.report") / "templates" / name).read_text(encoding="utf-8")


#: presets whose cards are CI fixtures (seconds of training, benign errors of metres), not results:
#: left out of the site unless asked for (``--include-fixtures``), and labelled so when shown
FIXTURE_PRESETS = ("smoke",)


def publishable(cards: list[dict[str, Any]], include_fixtures: bool = False) -> list[dict[str, Any]]:
    """The cards a published site shows: every one but the CI fixtures', unless asked for."""
    return cards if include_fixtures else [c for c in cards if not is_fixture(c.get("preset"))]


def is_fixture(preset: Any) -> bool:
    """A CI fixture's preset, with or without ``--set`` overrides (``smoke[train.epochs=2]``)."""
    return str(preset).split("[", 1)[0] in FIXTURE_PRESETS


def render_site(cards: list[dict[str, Any]], title: str = "trajrobust leaderboard", mlflow_url: str | None = None,
                provenance: str = "") -> str:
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
    prov = f'<p class="note">{html.escape(provenance)}</p>\n' if provenance else ""
    return string.Template(template("site.html")).substitute(
        title=html.escape(title), css=template("site.css"), js=template("site.js"), provenance=prov,
        cards=_script_json(data), columns=_script_json(COLUMNS))


def write_site(cards: list[dict[str, Any]], out_dir: str | Path, mlflow_url: str | None = None,
               note: str = "") -> Path:
    """``out_dir/index.html`` (and nothing else: the page needs no other file; other files there stay).
    The folder is swapped whole, so a reader or a kill sees the old page or the new one."""
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise ValueError(f"--site {out}: is a file, not a folder")
    page = render_site(cards, mlflow_url=mlflow_base(mlflow_url), provenance=note)
    with staged_output(out, keep=lambda rel: rel != "index.html") as stage:  # a kill leaves the old page
        atomic_write_text(stage / "index.html", page)
    return out / "index.html"
