"""``bench verify``: re-create a leaderboard entry's evaluation from what its card declares.

A card (``results/<name>/leaderboard/<dataset>/<preset>/<defense>.json``) is checked in three steps,
each giving rows of number / card / re-run / difference / tolerance / pass:

1. **What it declares can be had here**: the defense's plugin distribution and version and the
   predictor are installed; each re-created split has the card's dataset version (fingerprint);
   each cell's configuration, re-created from the card (dataset, preset, seed, predictor, defense,
   train attack), gives the cell's model key, so the threat model, limits and budgets are the
   card's; each shipped weights file has the card's SHA-256.
2. **Its numbers are its runs'**: the card's entry is rebuilt from the run export beside it
   (``results/<name>/runs``) by the code that wrote it, and every number must match (a doctored
   card fails here, naming the number).
3. **Its runs' numbers come from its models**: the shipped weights (``results/<name>/weights``) are
   re-evaluated on a seeded sample of each attack's attacked scenarios (``--full``: all of them),
   and each scenario's attacked metric and benign ADE are compared with the export's records.

The tolerances are in :data:`TOLERANCES`, each with its reason (docs/DETERMINISM.md, "Determinism: what holds
where").
"""

from __future__ import annotations

import dataclasses
import hashlib
import math
from dataclasses import dataclass
from importlib import metadata
from pathlib import Path
from typing import Any, Callable

import numpy as np

from trajrobust.hashing import stable_hash

#: name -> (tolerance, why); ``bench verify --help`` and the README print them
TOLERANCES: dict[str, tuple[float, str]] = {
    "card": (1e-6, "the card is rebuilt from its export by the same code: only the 6-decimal rounding may differ"),
    "retrain": (5.0, "five of the entry's own seed-to-seed standard deviations: a model trained again on another CPU "
                     "is another draw; regenerated under an emulated CPU without AVX2, quick seed 0's numbers moved "
                     "by a median 1.4 and at most 4.2 seed standard deviations (docs/DETERMINISM.md)"),
    "scenario": (1e-3, "one scenario's metric (m) from the same weights, the same attack and its seeded starts, in "
                       "another batch (a sample, not the whole subset): 0 here; at most 1.2e-5 m under an emulated "
                       "CPU without AVX2 (docs/DETERMINISM.md)"),
}
SAMPLE = 8  # attacked scenarios per cell and attack by default
PAPER_ATTACKS = ("ade", "lateral", "longitudinal")


@dataclass
class Check:
    number: str
    card: Any
    rerun: Any
    tolerance: str  # a TOLERANCES key, or "exact"
    ok: bool
    worst: float | None = None  # the largest per-scenario difference behind a mean
    allowed: float | None = None  # the tolerance in the number's own unit, where it is not the key's value

    @property
    def difference(self) -> float | None:
        if isinstance(self.card, (int, float)) and isinstance(self.rerun, (int, float)):
            return abs(float(self.card) - float(self.rerun))
        return None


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


def close(a: Any, b: Any, tol: float) -> bool:
    if isinstance(a, (int, float)) and isinstance(b, (int, float)) and not isinstance(a, bool):
        return (math.isnan(a) and math.isnan(b)) or abs(float(a) - float(b)) <= tol
    return a == b


def diff_leaves(card: Any, rebuilt: Any, path: str = "") -> list[tuple[str, Any, Any]]:
    """Every leaf of ``card`` that ``rebuilt`` does not have within the card tolerance: (path, card, rebuilt)."""
    tol = TOLERANCES["card"][0]
    if isinstance(card, dict) and isinstance(rebuilt, dict):
        out = []
        for k in sorted(set(card) | set(rebuilt)):
            out += diff_leaves(card.get(k), rebuilt.get(k), f"{path}.{k}" if path else str(k))
        return out
    if isinstance(card, list) and isinstance(rebuilt, list) and len(card) == len(rebuilt):
        return [d for i, (a, b) in enumerate(zip(card, rebuilt)) for d in diff_leaves(a, b, f"{path}[{i}]")]
    return [] if close(card, rebuilt, tol) else [(path, card, rebuilt)]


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
        data = load_report_data(None, [key[1]], key[2], source=ExportSource(export), model=key[3])
        _ENTRIES[key] = build_entries(data, bootstrap=key[4])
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
    """Each of the card's runs: its logged numbers (what the card averages: the benign ADE and each
    attack's own metric, attacked and benign, under every setting) are the means of its records
    (what the re-evaluation checks scenario by scenario), so neither can be changed alone."""
    from trajrobust.settings import split_scoped
    from trajrobust.store import schema as S
    from trajrobust.store.source import ExportSource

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
        for name, values in pairs:
            logged = float(row[name]) if name in row.index and row[name] == row[name] else float("nan")
            mean = float(np.nanmean(values.astype(float))) if len(values) else float("nan")
            n += 1
            if not close(logged, mean, TOLERANCES["card"][0]):
                out.append(Check(f"{label}: {name} = mean of its records", round(logged, 6), round(mean, 6),
                                 "card", False))
    if not [c for c in out if not c.ok]:
        out.append(Check(f"{n} logged numbers of {len(entry['card']['run_ids'])} runs = the means of their records",
                         "all", "all equal", "card", True))
    return out


def sample_ids(ids: list[str], n: int | None, key: dict[str, Any]) -> list[str]:
    """``n`` of ``ids`` by keyed hash (all when ``n`` is None), in their order."""
    if n is None or n >= len(ids):
        return list(ids)
    chosen = set(sorted(ids, key=lambda i: stable_hash({**key, "scenario": i}))[:n])
    return [i for i in ids if i in chosen]


def sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def reevaluate(entry: dict[str, Any], layout: Layout, *, seeds: list[int] | None, sample: int | None,
               cache_dir: Path, device: str, progress: bool, draw: int = 0,
               say: Callable[[str], None] = lambda _: None) -> list[Check]:
    """Step 1's configuration checks and step 3, for every model of the card whose weights are
    shipped (of ``seeds``, default all shipped ones)."""
    from trajrobust.checkpoint import CorruptCheckpoint  # torch: imported when a model is loaded
    from trajrobust.store.source import ExportSource

    models = entry["card"].get("models") or []
    if not models:
        return [Check("the card's models (weights by SHA-256)", "none listed", "-", "exact", False)]
    shipped = [m for m in models if m["weights_sha256"] and (layout.weights / f"{m['model_key']}.safetensors").is_file()]
    card_seeds = sorted({m["seed"] for m in models})
    foreign = [s_ for s_ in seeds or [] if s_ not in card_seeds]
    if foreign:
        return [Check(f"--seeds {foreign[0]}", f"the card's seeds {card_seeds}", "not a seed of the card", "exact", False)]
    if seeds is None:
        seeds = sorted({m["seed"] for m in shipped})
    todo = [m for m in models if m["seed"] in seeds]
    if not todo:
        return [Check(f"shipped weights in {layout.weights}", "at least one seed", "none", "exact", False)]
    source = ExportSource(layout.export)
    runs = source.cells([entry["dataset"]])
    out: list[Check] = []
    for m in todo:
        path = layout.weights / f"{m['model_key']}.safetensors"
        label = f"seed {m['seed']}, {m['train_attack']}"
        if not path.is_file():
            out.append(Check(f"{label}: weights {path.name}", m["weights_sha256"], "missing", "exact", False))
            continue
        digest = sha256(path)
        out.append(Check(f"{label}: weights SHA-256", m["weights_sha256"], digest, "exact", digest == m["weights_sha256"]))
        if digest != m["weights_sha256"]:
            continue
        row = runs[(runs["model_key"].astype(str) == m["model_key"]) & (runs["defense"] == entry["defense"])]
        if row.empty:
            out.append(Check(f"{label}: its run in {layout.export}", m["model_key"], "absent", "exact", False))
            continue
        say(f"{label}: re-evaluating")
        try:
            out += _reevaluate_one(entry, m, path, source.records(str(row["run_id"].iloc[0])), sample=sample,
                                   cache_dir=cache_dir, device=device, progress=progress, draw=draw)
        except CorruptCheckpoint as exc:  # weights of another network, or garbled: a failed check
            out.append(Check(f"{label}: weights load into the card's network", "loadable", str(exc), "exact", False))
    return out


def _reevaluate_one(entry: dict[str, Any], m: dict[str, Any], weights: Path, records: Any, *, sample: int | None,
                    cache_dir: Path, device: str, progress: bool, draw: int = 0) -> list[Check]:
    from trajrobust.api import ScenarioSet
    from trajrobust.checkpoint import load_weights
    from trajrobust.evaluate import evaluate_attack
    from trajrobust.predictor import DefendedPredictor
    from trajrobust.runkey import run_key
    from trajrobust.runner import RunConfig, Runner
    from trajrobust.settings import setting_budget
    from trajrobust.store.schema import TABLE_METRIC

    label = f"seed {m['seed']}, {m['train_attack']}"
    preset, overrides = split_preset(entry["preset"])
    runner = Runner(RunConfig(dataset=entry["dataset"], preset=preset, overrides=overrides, seed=m["seed"],
                              model=entry["card"]["predictor"]["name"], defense=entry["defense"],
                              train_attack=m["train_attack"] if m["train_attack"] != "none" else "ade",
                              test_attacks=[], cache_dir=cache_dir, device=device, progress=progress))
    out = []
    declared = entry["card"]["training"]["dataset_version"] or {}
    for role in ("train", "val", "test"):
        here = runner.split(role).cache_key
        out.append(Check(f"{label}: dataset version ({role} split)", declared.get(role), here, "exact",
                         declared.get(role) == here))
    # the card's own compute (its kernels and threads): evaluation is portable, so a verifier on other
    # kernels (native, no AVX2, ARM) re-creates the card's key rather than its own machine's
    spec = runner.spec(entry["defense"], m["train_attack"])
    declared = (entry["card"].get("training") or {}).get("compute")
    if spec.compute is not None and spec.compute.startswith("cpu-"):
        spec = dataclasses.replace(spec, compute=declared or f"cpu-{runner.threads}t")
    key = run_key(spec, scope="model")
    out.append(Check(f"{label}: model key of the re-created configuration", m["model_key"], key, "exact",
                     key == m["model_key"]))
    if not all(c.ok for c in out):
        return out
    defense = runner.defense(entry["defense"])
    net = load_weights(runner._network(defense), weights, runner.device).eval()
    predictor = DefendedPredictor(net, defense)
    test, p = runner.split("test"), runner.preset
    by_id = {s.scenario_id: s for s in test.scenarios}
    budget = setting_budget(p.eval_attack, p.eval_settings[0])
    for attack in PAPER_ATTACKS:
        mine = records[records["attack"] == attack]
        ids = sample_ids([str(i) for i in mine["scenario_id"]], sample,
                         {"verify": entry["defense"], "seed": m["seed"], "train_attack": m["train_attack"], "attack": attack,
                          "draw": draw})
        if not ids:
            continue
        sub = ScenarioSet(**{**test.__dict__, "scenarios": [by_id[i] for i in ids]})
        got = evaluate_attack(predictor, sub, attack, dataclasses.replace(budget, subset=None), seed=m["seed"],
                              batch_size=p.eval_batch_size, num_scales=p.model.num_scales, device=runner.device,
                              tau_m=float(entry["card"]["threat_model"]["success_tau_m"]), progress=False,
                              planning=p.planning).records.set_index("scenario_id")
        want = mine.set_index("scenario_id").loc[ids]
        metric = TABLE_METRIC[attack]
        for column, name in ((f"adv_{metric}", f"{attack} attack: {metric}"), ("ade", "benign ADE")):
            a, b = want[column].astype(float).to_numpy(), got.loc[ids, column].astype(float).to_numpy()
            worst = int(np.argmax(np.abs(a - b)))
            ok = bool(np.all(np.abs(a - b) <= TOLERANCES["scenario"][0]))
            out.append(Check(f"{label}: {name}, {len(ids)} scenarios (mean; worst {ids[worst]})",
                             round(float(a.mean()), 6), round(float(b.mean()), 6), "scenario", ok,
                             worst=float(np.abs(a - b).max())))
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


def split_preset(label: str) -> tuple[str, list[str]]:
    """``quick`` -> (quick, []); ``smoke[train.epochs=6,sizes.train=40]`` -> (smoke, [the overrides])."""
    if "[" not in label:
        return label, []
    name, rest = label.split("[", 1)
    return name, [x for x in rest.rstrip("]").split(",") if x]
