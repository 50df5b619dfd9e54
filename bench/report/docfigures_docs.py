"""Result figures of docs/REAL_DATA.md, docs/BUDGETS.md and docs/CERTIFIED.md, rendered from committed files.

The second half of ``trajrobust.report.docfigures`` (kept apart so that each module stays short): the
renderers here read ``results/apolloscape`` (its tuning tables and runs), ``results/quick`` (its
certify runs) and the budget study in ``docs/budgets/apolloscape``, and register themselves in
``docfigures.RENDERERS`` (as ``DOC_RENDERERS``). As there, a missing file or row is a
``FigureError`` naming it.
"""

from __future__ import annotations

import math
import statistics
from functools import partial
from pathlib import Path

import pyarrow.parquet as pq

from trajrobust import budgetstudy
from trajrobust.report.docfigures_io import FigureError, _cards, _json, _mean, _rel


def _runs(root: Path, folder: str, columns: list[str]) -> tuple[Path, list[dict]]:
    path = root / "results" / folder / "runs" / "runs.parquet"
    if not path.is_file():
        raise FigureError(f"{path}: missing (a doc figure is rendered from it)")
    return path, pq.read_table(path, columns=columns).to_pylist()


def _cells(rows: list[dict], path: Path, **match) -> list[dict]:
    """The rows of one cell over its seeds, in seed order (none is an error naming the file)."""
    hits = sorted((r for r in rows if all(r.get(k) == v for k, v in match.items())), key=lambda r: r["seed"])
    if not hits:
        raise FigureError(f"{path}: no runs with {', '.join(f'{k}={v}' for k, v in match.items())}")
    return hits


def _tuning(root: Path, name: str) -> tuple[Path, dict[str, list[dict]]]:
    """A tuning table (scripts/tune_predictor.py's JSON): its rows by configuration, in file order."""
    path = root / "results" / "apolloscape" / name
    rows = _json(path)
    if not isinstance(rows, list) or not rows:
        raise FigureError(f"{path}: no configurations")
    by: dict[str, list[dict]] = {}
    for r in rows:
        by.setdefault(r["name"], []).append(r)
    return path, {k: sorted(v, key=lambda r: r["seed"]) for k, v in by.items()}


def _overrides(r: dict) -> str:
    return " ".join(f"`{o}`" for o in r["overrides"]) or "(none)"


def apolloscape_cv(root: Path) -> str:
    """Constant velocity's ADE on the validation and test splits, and their sizes."""
    tpath, tuning = _tuning(root, "tuning_lanegcn.json")
    val = next(iter(tuning.values()))[0]
    rpath, rows = _runs(root, "apolloscape", ["defense", "model", "seed", "v1/benign/cv_ade", "v1/benign/scenarios"])
    test = _cells(rows, rpath, defense="original", model="lanegcn")[0]
    return (f"Constant velocity (mean velocity over the last 0.5 s) scores an ADE of {val['val_cv_ade']:.2f} m on "
            f"the whole validation split ({val['n_val']:,} scenarios, {_rel(root, tpath)}) and "
            f"{test['v1/benign/cv_ade']:.2f} m on the whole test split ({int(test['v1/benign/scenarios']):,} "
            f"scenarios, {_rel(root, rpath)}).\n")


#: how the LaneGCN tuning table names its configurations (the rest: their own name and overrides)
TUNING_LABELS = {"base": ("base (score weight 10)", "(round 1's choice)")}


def tuning_lanegcn(root: Path) -> str:
    """Round 2 of the LaneGCN tuning: every configuration over its seeds, on validation."""
    path, by = _tuning(root, "tuning_lanegcn.json")
    stats = {}
    for name, rows in by.items():
        ades = [r["val_ade"] for r in rows]
        stats[name] = (statistics.mean(ades), statistics.stdev(ades) if len(ades) > 1 else 0.0, ades,
                       statistics.mean(r["val_min_ade"] for r in rows), rows[0]["val_cv_ade"])
    best = min(stats, key=lambda n: stats[n][0])
    lines = ["| configuration | overrides | val ADE per seed (m) | mean ± sd | mean / CV ADE | mean minADE6 |",
             "|---|---|---|---|---|---|"]
    for name, rows in by.items():
        mean, sd, ades, min_ade, cv = stats[name]
        label, over = TUNING_LABELS.get(name, (name, _overrides(rows[0])))
        cells = [f"{mean:.3f} ± {sd:.3f}", f"{mean / cv:.3f}"]
        if name == best:
            label, cells = f"**{label} (chosen)**", [f"**{c}**" for c in cells]
        lines.append(f"| {label} | {over} | {' / '.join(f'{a:.3f}' for a in ades)} | {' | '.join(cells)} "
                     f"| {min_ade:.3f} |")
    if "base" not in stats:
        raise FigureError(f"{path}: no configuration named base")
    spread = {n: max(s[2]) - min(s[2]) for n, s in stats.items()}
    secs = [r["seconds"] for rows in by.values() for r in rows]
    seeds = ", ".join(str(r["seed"]) for r in by[best])
    return ("\n".join(lines) + "\n\n"
            f"Seeds {seeds}, {by[best][0]['n_val']:,} validation scenarios ({_rel(root, path)}). Seed spread "
            f"(highest minus lowest): {best} {spread[best]:.2f} m, base {spread['base']:.2f} m; mean minADE6: "
            f"{best} {stats[best][3]:.2f} m, base {stats['base'][3]:.2f} m; base's seed 0: "
            f"{by['base'][0]['val_ade']:.3f} m. Training took {min(secs):,.0f}-{max(secs):,.0f} s a model.\n")


def tuning_trajectron(root: Path) -> str:
    """The Trajectron++-style predictor's learning rates on validation (one seed)."""
    path, by = _tuning(root, "tuning_trajectron.json")
    if "base" not in by:
        raise FigureError(f"{path}: no configuration named base")
    lines = ["| configuration | overrides | val ADE (m) | val minADE6 | ADE / CV |", "|---|---|---|---|---|"]
    for name, rows in by.items():
        r = rows[0]
        label, over = ("base (kept)", "(the preset's 2e-3)") if name == "base" else (name, _overrides(r))
        lines.append(f"| {label} | {over} | {r['val_ade']:.3f} | {r['val_min_ade']:.3f} | {r['ade_over_cv']:.3f} |")
    ades = {n: rows[0]["val_ade"] for n, rows in by.items()}
    low = min(ades, key=ades.get)
    secs = [r["seconds"] for rows in by.values() for r in rows]
    seeds = sorted({r["seed"] for rows in by.values() for r in rows})
    return ("\n".join(lines) + "\n\n"
            f"Seed {', '.join(map(str, seeds))} ({_rel(root, path)}): the configurations span "
            f"{max(ades.values()) - min(ades.values()):.3f} m; the lowest, {low}, is "
            f"{ades['base'] - ades[low]:.3f} m below base; training took {min(secs):,.0f}-{max(secs):,.0f} s each.\n")


def apolloscape_test_original(root: Path) -> str:
    """Each predictor's Original on the whole test split, per seed (results/apolloscape's cells)."""
    cols = ["defense", "model", "seed", "v1/benign/ade", "v1/benign/min_ade", "v1/benign/cv_ade", "v1/benign/scenarios"]
    path, rows = _runs(root, "apolloscape", cols)
    lines = ["| predictor | test ADE per seed (m) | mean ± sd | mean / CV ADE | minADE6 per seed |", "|---|---|---|---|---|"]
    for model, label in (("lanegcn", "LaneGCN"), ("trajectron", "Trajectron++-style")):
        cells = _cells(rows, path, defense="original", model=model)
        ades = [c["v1/benign/ade"] for c in cells]
        sd = statistics.stdev(ades) if len(ades) > 1 else 0.0
        min_ades = " / ".join(f"{c['v1/benign/min_ade']:.2f}" for c in cells)
        lines.append(f"| {label} | {' / '.join(f'{a:.3f}' for a in ades)} | {statistics.mean(ades):.3f} ± {sd:.3f} "
                     f"| {statistics.mean(ades) / cells[0]['v1/benign/cv_ade']:.3f}x "
                     f"| {min_ades} |")
    return ("\n".join(lines) + "\n\n"
            f"Seeds {', '.join(str(c['seed']) for c in cells)}, all {int(cells[0]['v1/benign/scenarios']):,} test "
            f"scenarios, constant velocity {cells[0]['v1/benign/cv_ade']:.2f} m ({_rel(root, path)}).\n")


def _study(root: Path, dataset: str) -> tuple[Path, list[dict], dict, list[dict]]:
    base = root / "docs" / "budgets" / dataset
    paths = sorted((base / "rows").glob("*.json"))
    if not paths:
        raise FigureError(f"{base / 'rows'}: no rows (<defense>__<candidate>__s<seed>.json)")
    rows = [_json(p) for p in paths]
    chosen = _json(base / "chosen.json").get("candidates") or {}
    if not chosen:
        raise FigureError(f"{base / 'chosen.json'}: no candidates")
    seeds = sorted({r["seed"] for r in rows if r["defense"] == "original"})
    try:
        summary = budgetstudy.summarise(rows, seeds)
    except ValueError as e:
        raise FigureError(f"{base / 'rows'}: {e}") from None
    return base, rows, chosen, summary


def budgets_study(root: Path, dataset: str) -> str:
    """A dataset's budget study: Original, every defense's chosen candidate and Standard AT's others."""
    base, rows, chosen, summary = _study(root, dataset)
    orig = summary[0]
    by = {(r["defense"], r["candidate"]): r for r in summary}

    def cand(defense: str, name: str) -> dict:
        if (defense, name) not in by:
            raise FigureError(f"{base / 'rows'}: {defense} / {name} not measured on every seed")
        return by[(defense, name)]

    def mit(r: dict) -> str:
        return f"{1 - r['val_robust'] / orig['val_robust']:.1%}".replace("%", " %")

    lines = ["| defense | chosen candidate | benign cost | robust error (m) | below Original's | the preset's budget |",
             "|---|---|---|---|---|---|"]
    for defense, name in chosen.items():
        r, preset = cand(defense, name), cand(defense, "preset")
        lines.append(f"| {defense} | {name} | {r['benign_cost']:.2f}x | {r['val_robust']:.2f} | {mit(r)} "
                     f"| {mit(preset)} at {preset['benign_cost']:.2f}x |")
    order = [c.name for c in budgetstudy.grid("standard-at")]
    others = sorted((r for r in summary if r["defense"] == "standard-at"
                     and r["candidate"] not in ("preset", chosen.get("standard-at"))),
                    key=lambda r: order.index(r["candidate"]) if r["candidate"] in order else len(order))
    over = budgetstudy.MAX_BENIGN_COST
    other_s = "; ".join(f"{r['candidate']} {mit(r)} at {r['benign_cost']:.2f}x"
                        + (" (over the bound)" if r["benign_cost"] > over else "") for r in others)
    seeds = ", ".join(str(s) for s in sorted({r["seed"] for r in rows}))
    return ("\n".join(lines) + "\n\n"
            f"Validation only, seeds {seeds}: Original's benign ADE {orig['val_ade']:.3f} m, robust error "
            f"{orig['val_robust']:.3f} m; {len(rows)} rows (one per candidate and seed, Original's included, "
            f"{len({r['model_key'] for r in rows})} distinct models). Standard AT's other candidates: {other_s} "
            f"({_rel(root, base)}: rows/, chosen.json).\n")


def budgets_test(root: Path, dataset: str, folder: str) -> str:
    """The budgeted defenses on test (results/FOLDER): mitigation and benign cost per train attack."""
    _, _, chosen, _ = _study(root, dataset)
    where, cards = _cards(root, folder)
    by = {c["defense"]: c for c in cards}
    path, rows = _runs(root, folder, ["defense", "train_attack", "model", "seed", "v1/benign/ade"])
    orig = statistics.mean(c["v1/benign/ade"] for c in _cells(rows, path, defense="original", model="lanegcn"))
    attacks = ("ade", "lateral", "longitudinal")
    lines = ["| defense | mitigation (%) [95 % CI] | benign cost, trained on ADE / lateral / longitudinal |",
             "|---|---|---|"]
    for defense in chosen:
        if defense not in by:
            raise FigureError(f"{where}/{defense}.json: missing")
        c = by[defense]
        lo, hi = c["mitigation_pct"]["ci95"]
        trained = [a for a in attacks if any(r["defense"] == defense and r["train_attack"] == a for r in rows)] or ["none"]
        costs = [statistics.mean(r["v1/benign/ade"] for r in _cells(rows, path, defense=defense, train_attack=a,
                                                                      model="lanegcn")) / orig for a in trained]
        lines.append(f"| {defense} | {_mean(c, 'mitigation_pct', where):.1f} [{lo:.1f}, {hi:.1f}] "
                     f"| {' / '.join(f'{x:.2f}x' for x in costs)} |")
    return ("\n".join(lines) + "\n\n"
            f"Three seeds, default setting, benign cost on the whole test split against Original's "
            f"{orig:.3f} m ({_rel(root, where)}, {_rel(root, path)}).\n")


def _certify_runs(root: Path) -> tuple[Path, list[dict]]:
    path = root / "results" / "quick" / "runs" / "certified.json"
    runs = _json(path)
    if not isinstance(runs, list) or not runs:
        raise FigureError(f"{path}: no certify runs")
    return path, runs


def certified_quick(root: Path) -> str:
    """results/quick's certify runs: bounds per defense at every radius."""
    path, runs = _certify_runs(root)
    radii = list(runs[0]["doc"]["radii"])
    lines = [f"| defense | smoothed ADE | base ADE | ADE bound r = {' / '.join(radii)} m | lateral upper bound, "
             f"r = {radii[0]} / {radii[-1]} m | longitudinal upper bound, r = {radii[0]} / {radii[-1]} m "
             f"| within {runs[0]['doc']['settings']['within_m']:g} m, r = {radii[0]} m |", "|---|---|---|---|---|---|---|"]
    for run in runs:
        doc, name = run["doc"], run["defense"] + (f" ({run['train_attack']})" if run["train_attack"] != "none" else "")
        try:
            rs = [doc["radii"][r] for r in radii]
        except KeyError:
            raise FigureError(f"{path}: run {run.get('run_id')} lacks a radius of {radii}") from None
        bounds = " / ".join(f"{r['ade_upper']:.2f}" for r in rs)
        lines.append(f"| {name} | {doc['benign_ade_smoothed']:.3f} | {doc['benign_ade_base']:.3f} "
                     f"| {bounds} "
                     f"| {rs[0]['lateral_upper']:.2f} / {rs[-1]['lateral_upper']:.2f} "
                     f"| {rs[0]['longitudinal_upper']:.2f} / {rs[-1]['longitudinal_upper']:.2f} "
                     f"| {round(rs[0]['certified_within'] * rs[0]['scenarios'])} of {rs[0]['scenarios']} |")
    s = runs[0]["doc"]["settings"]
    seeds = ", ".join(sorted({str(r["seed"]) for r in runs}))
    return ("\n".join(lines) + "\n\n"
            f"Seed {seeds}, {runs[0]['doc']['scenarios']} scenarios of the quick evaluation subset, sigma "
            f"{s['sigma_m']:g} m, N {s['samples']}, alpha {s['alpha']:g}, {s['aggregate']} "
            f"({_rel(root, path)}).\n")


def certified_attack_reach(root: Path) -> str:
    """How far the quick Original's default ADE attack moves the history, against the certified radii."""
    path, rows = _runs(root, "quick", ["defense", "model", "seed", "v1/ade/effective_deviation_m"])
    dev = [c["v1/ade/effective_deviation_m"] for c in _cells(rows, path, defense="original", model="lanegcn")]
    t_hist = _certify_runs(root)[1][0]["doc"]["settings"]["t_hist"]
    return (f"On `results/quick`'s Original, the default ADE attack's mean per-frame deviation is "
            f"{min(dev):.2f}-{max(dev):.2f} m over the seeds ({_rel(root, path)}). By Cauchy-Schwarz its l2 norm is "
            f"then at least sqrt({t_hist}) x {min(dev):.2f} = {math.sqrt(t_hist) * min(dev):.1f} m.\n")


#: merged into docfigures.RENDERERS
DOC_RENDERERS = {
    "apolloscape-cv": apolloscape_cv, "tuning-lanegcn": tuning_lanegcn, "tuning-trajectron": tuning_trajectron,
    "apolloscape-test-original": apolloscape_test_original, "budgets-apolloscape": partial(budgets_study, dataset="apolloscape"),
    "budgets-apolloscape-test": partial(budgets_test, dataset="apolloscape", folder="apolloscape"),
    "budgets-synthetic": partial(budgets_study, dataset="synthetic"),
    "budgets-quick-test": partial(budgets_test, dataset="synthetic", folder="quick"), "certified-quick": certified_quick,
    "certified-attack-reach": certified_attack_reach,
}
