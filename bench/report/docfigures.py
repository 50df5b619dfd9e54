"""Result figures quoted in the README and docs/, rendered from the committed results folders.

A doc quotes a figure only inside a marked block::

    <!-- results:begin NAME -->
    (text rendered by RENDERERS[NAME] from results/*)
    <!-- results:end NAME -->

``scripts/render_doc_figures.py`` rewrites every block; ``--check`` names the stale ones instead,
and tests/test_doc_figures.py runs that check, so a regenerated results folder whose figures were
not re-rendered fails the tests. Each renderer (here and in ``docfigures_docs``) reads only committed
files under ``results/`` (and the budget study under ``docs/budgets/``) and
raises ``FigureError`` naming the file when a row it needs is missing.
"""

from __future__ import annotations

import re
from collections import Counter
from pathlib import Path
from typing import Callable

import pyarrow.parquet as pq

from trajrobust.report.docfigures_docs import DOC_RENDERERS
from trajrobust.report.docfigures_io import (  # noqa: F401 - FigureError is this module's API too
    FigureError, _cards, _csv, _json, _mean, _pct, _rel, _row, _signed)

BLOCK = re.compile(r"(<!-- results:begin (?P<name>[\w.-]+) -->\n)(?P<body>.*?)(<!-- results:end (?P=name) -->)", re.S)
MARKER = re.compile(r"<!-- results:(begin|end) ([\w.-]+) -->")
#: the folders whose figures the docs quote, in the order the docs present them
FOLDERS = ("apolloscape", "quick", "smoke")


# --- the blocks ----------------------------------------------------------------------------------

def headline(root: Path) -> str:
    """The README's table: every defense on ApolloScape, from the results/apolloscape cards and claims."""
    where, cards = _cards(root, "apolloscape")
    # the rank is the audit's worst case where the folder has an audit: show the number it ranks by
    audited = any((c.get("audit") or {}).get("worst_case_robust_error") is not None for c in cards)
    lines = ["| rank | defense |" + (" audit worst case (m) |" if audited else "")
             + " robust error (m) | mitigation (%) [95 % CI] | mitigation of the added error (%) "
             "| benign ADE (m) | the paper's mitigation (%) |", "|---|---|---|---|---|---|---|" + ("---|" if audited else "")]
    for c in cards:
        paper = (c.get("reported") or {}).get("mitigation_pct")
        paper_s = "(reference)" if c.get("defense") == "original" else ("—" if paper is None else f"{paper:.1f}")
        worst = (c.get("audit") or {}).get("worst_case_robust_error")
        worst_s = (f" {worst:.2f} |" if worst is not None else " — |") if audited else ""
        lines.append(f"| {c['rank']} | {c['name']} |{worst_s} {_mean(c, 'robust_error', where):.2f} "
                     f"| {_pct(c, 'mitigation_pct', where)} | {_pct(c, 'mitigation_added_pct', where)} "
                     f"| {c['metrics']['benign_ade']['mean']:.2f} | {paper_s} |")
    first = cards[0]["card"]
    seeds = ", ".join(str(s) for s in cards[0]["seeds"])
    claims_path = root / "results" / "apolloscape" / "claims.csv"
    verdicts = Counter(r["verdict"] for r in _csv(claims_path) if r["measure"] == "attacked metric")
    if not verdicts:
        raise FigureError(f"{claims_path}: no claims on the attacked metric")
    counts = ", ".join(f"{n} {v}" for v, n in sorted(verdicts.items()))
    commits = ", ".join(c[:10] for c in first["commits"])
    return ("\n".join(lines) + "\n\n"
            f"Preset `{cards[0]['preset']}`, seeds {seeds}, {first['threat_model']['subset']} attacked test scenarios "
            f"per seed and attack, default evaluation setting, code at {commits} ({_rel(root, where)}); ranked by "
            f"{cards[0]['ranked_by']}. "
            f"Of the paper's {sum(verdicts.values())} claims on the attacked metric: {counts} "
            f"({_rel(root, claims_path)}).\n")


def ssat_apolloscape(root: Path) -> str:
    """SSAT's mitigation on ApolloScape beside the paper's, one sentence."""
    where, cards = _cards(root, "apolloscape")
    ssat = [c for c in cards if c.get("defense") == "ssat"]
    if not ssat:
        raise FigureError(f"{where}/ssat.json: missing")
    c = ssat[0]
    paper = (c.get("reported") or {}).get("mitigation_pct")
    if paper is None:
        raise FigureError(f"{where}/ssat.json: no reported.mitigation_pct (the paper's)")
    lo, hi = c["mitigation_pct"]["ci95"]
    return (f"SSAT's mitigation on ApolloScape is {_mean(c, 'mitigation_pct', where):.1f} % [{lo:.1f}, {hi:.1f}] "
            "(default setting; "
            f"{c['paper_setting']['mitigation_pct']['mean']:.1f} % in the paper setting) against the paper's "
            f"{paper:.1f} % ({_rel(root, where)}/ssat.json).\n")


#: the README's main job: (model, defense, train attack) of the seed-0 cells it trains
MAIN_JOB = (("`original`", "original", "none"), ("`ssat-benign`", "ssat-benign", "none"),
            ("`ssat`, ADE attack", "ssat", "ade"))


def main_job(root: Path) -> str:
    """The main command's three models: results/quick's seed-0 cells, their keys, weights and numbers."""
    runs_path = root / "results" / "quick" / "runs" / "runs.parquet"
    if not runs_path.is_file():
        raise FigureError(f"{runs_path}: missing (a doc figure is rendered from it)")
    cols = ["defense", "train_attack", "seed", "model", "model_key", "v1/benign/ade", "v1/ade/ade"]
    runs = pq.read_table(runs_path, columns=cols).to_pylist()
    weights_path = root / "results" / "quick" / "runs" / "weights.json"
    weights = _json(weights_path)
    lines = ["| model | model key | SHA-256 of `model.safetensors` |", "|---|---|---|"]
    for label, defense, attack in MAIN_JOB:
        hits = [r for r in runs if (r["defense"], r["train_attack"], r["seed"], r["model"])
                == (defense, attack, 0, "lanegcn")]
        if len(hits) != 1:
            raise FigureError(f"{runs_path}: {len(hits)} runs of {defense}/{attack}, seed 0, lanegcn (one expected)")
        key = hits[0]["model_key"]
        if key not in weights:
            raise FigureError(f"{weights_path}: no weights for model key {key} ({defense}/{attack})")
        lines.append(f"| {label} | `{key}` | `{weights[key]}` |")
    last = hits[0]
    return ("\n".join(lines) + "\n\n"
            f"The last prints benign ADE {last['v1/benign/ade']:.3f} m and {last['v1/ade/ade']:.3f} m under the ADE "
            f"attack (default setting; {_rel(root, runs_path)}).\n")


def shipped_weights(root: Path) -> str:
    """What each results folder ships: models, their size, and the whole folder's size."""
    lines = ["| results folder | preset | models shipped | weights (MB) |", "|---|---|---|---|"]
    for folder in FOLDERS:
        base = root / "results" / folder
        meta = _json(base / "meta.json")
        files = sorted((base / "weights").glob("*.safetensors"))
        size = sum(f.stat().st_size for f in files)
        shipped = f"{len(files)}" if files else "none"
        lines.append(f"| `results/{folder}` | `{meta['preset']}` | {shipped} | {size / 1e6:.1f} |")
    return "\n".join(lines) + "\n"


def _table1(path: Path, kind: str, metric: str) -> float:
    rows = _csv(path)
    return float(_row(rows, path, defense="original", model="lanegcn", metric=metric, kind=kind)["mean"])


def original_settings(root: Path) -> str:
    """The original LaneGCN under both evaluation settings on each dataset (Table 1 of each folder)."""
    lines = ["| data | setting | benign ADE | attacked ADE | ratio | lateral | longitudinal |",
             "|---|---|---|---|---|---|---|"]
    for folder in ("quick", "apolloscape"):
        for setting, sub in (("default", ""), ("paper", "paper/")):
            path = root / "results" / folder / f"{sub}table1.csv"
            benign, attacked = _table1(path, "benign", "ade"), _table1(path, "attack", "ade")
            lat, lon = _table1(path, "attack", "lateral"), _table1(path, "attack", "longitudinal")
            meta = _json(root / "results" / folder / "meta.json")
            label = f"{', '.join(meta['datasets'])}, {meta['preset']} (`results/{folder}`)"
            lines.append(f"| {label} | {setting} | {benign:.2f} | {attacked:.2f} | {attacked / benign:.2f}x "
                         f"| {_signed(lat)} | {_signed(lon)} |")
    return "\n".join(lines) + "\n"


def matrix_cost(root: Path) -> str:
    """Each committed matrix's size and wall time, with the commit that ran it (meta.json)."""
    lines = ["| results folder | preset | runs | seeds | matrix wall time (min) | cells' own time (min) | device | commit |",
             "|---|---|---|---|---|---|---|---|"]
    for folder in FOLDERS:
        meta = _json(root / "results" / folder / "meta.json")
        seeds = "; ".join(f"{d}: {','.join(map(str, s))}" for d, s in meta["seeds"].items())
        lines.append(f"| `results/{folder}` | `{meta['preset']}` | {meta['runs']} | {seeds} "
                     f"| {meta['wall_seconds'] / 60:.1f} | {meta['cells_wall_seconds'] / 60:.1f} | {', '.join(meta['devices'])} "
                     f"| {', '.join(c[:10] for c in meta['commits'])} |")
    return "\n".join(lines) + "\n"


RENDERERS: dict[str, Callable[[Path], str]] = {
    "headline": headline, "ssat-apolloscape": ssat_apolloscape, "main-job": main_job,
    "shipped-weights": shipped_weights, "original-settings": original_settings, "matrix-cost": matrix_cost,
    **DOC_RENDERERS,  # the docs' other blocks (REAL_DATA, BUDGETS, CERTIFIED)
}


# --- blocks in docs ------------------------------------------------------------------------------

def doc_files(root: Path) -> list[Path]:
    """Every file that may quote a figure: the README, CONTRIBUTING and docs/."""
    return [p for p in [root / "README.md", root / "CONTRIBUTING.md", *sorted((root / "docs").rglob("*.md"))]
            if p.is_file()]


def _check_markers(text: str, path: Path) -> None:
    """Every begin has its end, in order, and names a known block (a typo would hide a figure)."""
    open_name = None
    for m in MARKER.finditer(text):
        kind, name = m.groups()
        if kind == "begin" and open_name is not None:
            raise FigureError(f"{path}: block {open_name} has no '<!-- results:end {open_name} -->' before {name}")
        if kind == "begin" and name in RENDERERS:
            open_name = name
        elif kind == "end" and name == open_name:
            open_name = None
        else:
            known = ", ".join(sorted(RENDERERS))
            raise FigureError(f"{path}: unexpected '<!-- results:{kind} {name} -->' (known blocks: {known})")
    if open_name:
        raise FigureError(f"{path}: block {open_name} has no '<!-- results:end {open_name} -->'")


def render_text(text: str, root: Path, path: Path) -> tuple[str, list[str]]:
    """The text with every block rendered, and the names of the blocks that changed."""
    _check_markers(text, path)
    cache: dict[str, str] = {}
    changed: list[str] = []

    def sub(m: re.Match) -> str:
        name = m.group("name")
        body = cache.setdefault(name, RENDERERS[name](root))
        if body != m.group("body"):
            changed.append(name)
        return m.group(1) + body + m.group(4)

    return BLOCK.sub(sub, text), changed


def render_all(root: Path, write: bool) -> list[str]:
    """Render every doc's blocks; write them back if asked. Returns 'file: block NAME' of each stale block."""
    stale = []
    for path in doc_files(root):
        text = path.read_text()
        new, changed = render_text(text, root, path)
        stale += [f"{_rel(root, path)}: block {name}" for name in changed]
        if write and new != text:
            path.write_text(new)
    return stale
