"""``bench verify``: re-create a leaderboard entry's evaluation from what its card declares.

A card (``results/<name>/leaderboard/<dataset>/<preset>/<defense>.json``) is checked in four steps,
each giving rows of number / card / re-run / difference / tolerance / pass:

1. **What it declares can be had here**: the defense's plugin distribution and version and the
   predictor are installed; each re-created split has the card's dataset version (fingerprint);
   each cell's configuration, re-created from the card (dataset, preset, seed, predictor, defense,
   train attack), gives the cell's model key, and its threat model (budget, limits, optimiser,
   settings) is the one the card declares and the run logged; each shipped weights file has the
   card's SHA-256, and every seed ships its weights.
2. **Its numbers are its runs'**: the card's entry is rebuilt from the run export beside it
   (``results/<name>/runs``, one run per cell) by the code that wrote it, and every number must
   match (a doctored card fails here, naming the number); each run's logged numbers (benign,
   attacked, planning) are the means of its records.
3. **Its runs' numbers come from its models** (:mod:`trajrobust.reevaluate`): every model's shipped
   weights (``results/<name>/weights``) are re-evaluated on a keyed sample of every population of
   records the card averages (benign; each attack under each setting; ``--full``: all of them), and
   each scenario's metrics, success, perturbation size and planning columns are compared with the
   export's records.
4. **Its audit is its records', and they are its models'** (:mod:`trajrobust.reevaluate_audit`):
   the card's audit (worst-case robust error, per seed, flags) and each audit's summary, worst case
   and flags are recomputed from the exported audit records; then, under the configuration and
   audit budget re-created from the card, every ensemble member attacks the shipped weights again
   on a keyed sample of the audited scenarios, compared scenario by scenario with those records,
   member by member and for the worst case.
5. **Its certified bounds are its records', and they are its models'**
   (:mod:`trajrobust.reevaluate_certified`): the card's ``certified`` block and each certify run's
   per-radius summary are recomputed from the exported certify records; then the shipped weights
   are certified again under the settings each run logged, on a keyed sample of its scenarios (the
   certify noise is keyed per scenario), and each scenario's bounds are compared with the records.

The tolerances are in :data:`trajrobust.checks.TOLERANCES`, each with its reason (docs/DETERMINISM.md, "Determinism: what holds
where").
"""

from __future__ import annotations

from dataclasses import dataclass
from importlib import metadata
from pathlib import Path
from typing import Any, Callable

import numpy as np

from trajrobust.checks import TOLERANCES, Check, close, diff_leaves, split_preset
from trajrobust.reevaluate import reevaluate, sample_ids, sha256  # noqa: F401 - step 3, bench verify's API
from trajrobust.reevaluate_audit import check_audit, reevaluate_audit  # noqa: F401 - step 4, the card's audit
from trajrobust.reevaluate_certified import check_certified, reevaluate_certified  # noqa: F401 - step 5

SAMPLE = 8  # attacked scenarios per cell and attack by default
PAPER_ATTACKS = ("ade", "lateral", "longitudinal")


@dataclass
class Layout:
    """Where a card's export and weights lie: ``results/<name>/leaderboard/<ds>/<preset>/<d>.json``."""

    card: Path
    export: Path
    weights: Path

    @classmethod
    def of(cls, card: Path, export: Path | None = None, weights: Path | None = None) -> "Layout":
        root = card.resolve().parents[3] if len(card.resolve().parents) > 3 else card.parent
        return cls(card, export or root / "runs", weights or root / "weights")


def check_declared(entry: dict[str, Any]) -> list[Check]:
    """The defense's and the predictor's sources as the card names them, installed here."""
    from trajrobust.registry import DEFENSES, MODELS

    out = []
    for what, registry, name, declared in (("defense", DEFENSES, entry["defense"], entry["card"]["source"]),
                                           ("predictor", MODELS, entry["card"]["predictor"]["name"],
                                            entry["card"]["predictor"]["source"])):
        if name not in registry:
            hint = f"install {declared}" if declared != "built-in" else "a built-in of another trajrobust version"
            out.append(Check(f"{what} {name}: installed", declared, "not installed", "exact", False))
            out[-1].rerun = f"not installed ({hint})"
            continue
        here = registry.source(name)
        if declared != "built-in" and " " in declared:  # "<distribution> <version>"
            dist, version = declared.rsplit(" ", 1)
            try:
                here = f"{dist} {metadata.version(dist)}"
            except metadata.PackageNotFoundError:
                here = f"{dist} not installed"
            ok = here == f"{dist} {version}" and registry.source(name) == declared
        else:
            ok = here == declared
        out.append(Check(f"{what} {name}: source and version", declared, here, "exact", ok))
    return out


_ENTRIES: dict[tuple[Any, ...], list[dict[str, Any]]] = {}


def check_card_numbers(entry: dict[str, Any], export: Path) -> list[Check]:
    """The entry rebuilt from ``export`` beside it, number for number."""
    from trajrobust.report.leaderboard import build_entries
    from trajrobust.report.load import load_report_data
    from trajrobust.store.source import ExportSource

    key = (str(export.resolve()), entry["dataset"], entry["preset"], entry["card"]["predictor"]["name"],
           int(entry["bootstrap"]["resamples"]))
    if key not in _ENTRIES:  # one rebuild per export, however many of its cards are verified
        try:
            data = load_report_data(None, [key[1]], key[2], source=ExportSource(export), model=key[3])
            _ENTRIES[key] = build_entries(data, bootstrap=key[4])
        except ValueError as exc:  # two runs of a cell, a bad file: the export is not one entry's source
            return [Check(f"the entry rebuilt from {export}", "rebuildable", str(exc), "exact", False)]
    rebuilt = [e for e in _ENTRIES[key] if e["defense"] == entry["defense"]]
    if not rebuilt:
        return [Check(f"entry {entry['defense']} in {export}", "present", "absent", "exact", False)]
    mine = {k: v for k, v in rebuilt[0].items() if not k.startswith("_")}
    card = {k: v for k, v in entry.items() if not k.startswith("_") and k != "verified"}
    diffs = diff_leaves(card, mine)
    if not diffs:
        return [Check(f"every number of the card, rebuilt from {export.name}/", "all", "all equal", "card", True)]
    return [Check(path, a, b, "card", False) for path, a, b in diffs]


def check_runs_against_records(entry: dict[str, Any], export: Path) -> list[Check]:
    """Each of the card's runs: its logged numbers (what the card averages: the benign ADE, each
    attack's own metric, attacked and benign, and its planning rates, under every setting) are the
    means of its records (what the re-evaluation checks scenario by scenario), so neither can be
    changed alone."""
    from trajrobust.planning import PlanningRule, record_columns
    from trajrobust.settings import split_scoped
    from trajrobust.store import schema as S
    from trajrobust.store.source import ExportSource

    planning_columns = record_columns(PlanningRule())
    source = ExportSource(export)
    runs = source.cells([entry["dataset"]]).set_index("run_id")
    out, n = [], 0
    for run_id in entry["card"]["run_ids"]:
        if run_id not in runs.index:
            out.append(Check(f"run {run_id}: in {export}", "present", "absent", "exact", False))
            continue
        row, rec = runs.loc[run_id], source.records(run_id)
        label = f"run {run_id[:8]} ({row['defense']}/{row['train_attack']}/seed{row['seed']})"
        pairs = [(S.benign_metric("ade"), rec.loc[rec["attack"] == "none", "ade"])]
        for key in sorted(set(map(str, rec["attack"])) - {"none"}):
            metric = S.TABLE_METRIC.get(split_scoped(key)[1], "ade")
            rows = rec[rec["attack"] == key]
            pairs += [(S.attack_metric(key, metric), rows[f"adv_{metric}"]),
                      (S.attack_metric(key, metric, benign=True), rows[metric])]
            # the planning rates the card shows, where the run logged them (runs from before the rule did not)
            pairs += [(S.attack_metric(key, c), rows[c] if c in rows.columns else None)
                      for c in planning_columns if S.attack_metric(key, c) in row.index
                      and row[S.attack_metric(key, c)] == row[S.attack_metric(key, c)]]
        for name, values in pairs:
            logged = float(row[name]) if name in row.index and row[name] == row[name] else float("nan")
            if values is None:  # a logged planning rate without its records column (an older export)
                out.append(Check(f"{label}: {name}: its records column in the export", "present", "missing",
                                 "exact", False))
                continue
            finite = values.astype(float)
            mean = float(np.nanmean(finite)) if finite.notna().any() else float("nan")
            n += 1
            if not close(logged, mean, TOLERANCES["card"][0]):
                out.append(Check(f"{label}: {name} = mean of its records", round(logged, 6), round(mean, 6),
                                 "card", False))
    if not [c for c in out if not c.ok]:
        out.append(Check(f"{n} logged numbers of {len(entry['card']['run_ids'])} runs = the means of their records",
                         "all", "all equal", "card", True))
    return out


#: the card's numbers a retrain re-measures: card metric -> (attack, the attack's table metric)
RETRAIN_NUMBERS = {"benign_ade": ("none", "ade"), "ade_attack": ("ade", "ade"),
                   "lateral_attack": ("lateral", "lateral"), "longitudinal_attack": ("longitudinal", "longitudinal")}


def retrain(entry: dict[str, Any], *, seeds: list[int] | None, cache_dir: Path, device: str, progress: bool,
            say: Callable[[str], None] = lambda _: None) -> list[Check]:
    """``--retrain``: each cell of ``seeds`` (default the card's first) trained again from scratch,
    in a cache of its own (the dataset splits copied from ``cache_dir``), and evaluated as the matrix
    does; each number, averaged over the seed's train attacks as the card averages it, must lie
    within five of the entry's seed standard deviations of the card's value for that seed."""
    import shutil
    import tempfile

    from trajrobust import cachepaths
    from trajrobust.runner import RunConfig, Runner
    from trajrobust.store.schema import TABLE_METRIC

    card_seeds = [int(x) for x in entry["seeds"]]
    seeds = seeds or card_seeds[:1]
    missing = [s_ for s_ in seeds if s_ not in card_seeds]
    if missing:
        return [Check(f"--retrain seed {missing[0]}", f"seeds {card_seeds}", "not a seed of the card", "exact", False)]
    preset, overrides = split_preset(entry["preset"])
    out = []
    with tempfile.TemporaryDirectory(prefix="trajrobust-retrain-") as tmp:
        fresh = Path(tmp)
        data = cachepaths.dataset_dir(cache_dir, entry["dataset"])
        if data.is_dir():  # the splits are not what is verified: no need to build them again
            shutil.copytree(data, cachepaths.dataset_dir(fresh, entry["dataset"]))
        for seed in seeds:
            values: dict[str, list[float]] = {k: [] for k in RETRAIN_NUMBERS}
            for m in [m for m in entry["card"]["models"] if m["seed"] == seed]:
                say(f"seed {seed}, {m['train_attack']}: training again")
                runner = Runner(RunConfig(dataset=entry["dataset"], preset=preset, overrides=overrides, seed=seed,
                                          model=entry["card"]["predictor"]["name"], defense=entry["defense"],
                                          train_attack=m["train_attack"] if m["train_attack"] != "none" else "ade",
                                          test_attacks=list(PAPER_ATTACKS), cache_dir=fresh, device=device,
                                          progress=progress))
                result = runner.run()
                for name, (attack, metric) in RETRAIN_NUMBERS.items():
                    values[name].append(float(result.benign["all"][metric]) if attack == "none"
                                        else float(result.attacks[attack][f"{TABLE_METRIC[attack]}_adv"]))
            for name, got in values.items():
                stat = entry["metrics"][name]
                card = float(stat["per_seed"][card_seeds.index(seed)])
                std = stat.get("std")
                # one seed has no spread: then only the same bits pass (a machine of the same kind)
                allowed = TOLERANCES["retrain"][0] * float(std) if std else TOLERANCES["scenario"][0]
                rerun = float(np.mean(got))
                out.append(Check(f"seed {seed} retrained: {name} (mean over {len(got)} train attacks)", round(card, 6),
                                 round(rerun, 6), "retrain" if std else "scenario", abs(card - rerun) <= allowed,
                                 allowed=allowed))
    return out
