"""``bench verify``'s step 3: every number a card reports, re-evaluated from its shipped weights.

For each model of the card (every seed and train attack; a seed without its weights fails), the
cell's configuration is re-created from the card (dataset, preset, seed, predictor, defense, train
attack) and must give the card's model key, the card's dataset versions and the card's declared
threat model; then the weights (whose SHA-256 the card gives) are evaluated again on a keyed
sample of the export's records, under the configuration's own budget:

- the benign rows (``attack = none``, the whole test split): ADE and the attacks' own metrics;
- every attack under every evaluation setting (``ade`` ... and ``paper.ade`` ...): the attacked
  and benign metric of each scenario, and its lane-invasion and off-road columns
  (:mod:`trajrobust.planning`), which the card's planning rates average.

The sample (``--sample N`` scenarios per model, setting and attack, and N benign ones; ``None``:
all) is drawn by a keyed hash with a key the card's author does not know (``--draw``), over every
one of those populations, so no number is left out of what may be checked.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from pathlib import Path
from typing import Any, Callable

import numpy as np

from trajrobust.checks import TOLERANCES, Check, split_preset
from trajrobust.hashing import stable_hash

SCENARIO_TOLERANCE = TOLERANCES["scenario"][0]


def sample_ids(ids: list[str], n: int | None, key: dict[str, Any]) -> list[str]:
    """``n`` of ``ids`` by keyed hash (all when ``n`` is None), in their order."""
    if n is None or n >= len(ids):
        return list(ids)
    chosen = set(sorted(ids, key=lambda i: stable_hash({**key, "scenario": i}))[:n])
    return [i for i in ids if i in chosen]


def with_extremes(ids: list[str], values: Any, chosen: list[str], k: int = 2) -> list[str]:
    """``chosen`` and the ``k`` rows of ``values`` (aligned with ``ids``) that pull the mean most
    each way: one absurd row would otherwise escape most random draws."""
    v = np.asarray(values, dtype=float)
    order = [i for i in np.argsort(np.where(np.isnan(v), np.inf, v), kind="mergesort")]
    ends = {ids[i] for i in order[:k]} | {ids[i] for i in order[::-1][:k]}
    keep = set(chosen) | ends
    return [i for i in ids if i in keep]


def population_check(label: str, got: list[str], want: list[str]) -> Any:
    """The records of one population hold exactly the scenarios the configuration produces, each once."""
    dup = sorted({i for i in got if got.count(i) > 1}) if len(set(got)) != len(got) else []
    extra, missing = sorted(set(got) - set(want)), sorted(set(want) - set(got))
    bad = ([f"{len(dup)} twice ({dup[0]})"] if dup else []) + ([f"{len(extra)} not drawn ({extra[0]})"] if extra else []) \
        + ([f"{len(missing)} missing ({missing[0]})"] if missing else [])
    return Check(f"{label}: its records are the configuration's {len(want)} scenarios, each once", len(want),
                 "; ".join(bad) or len(got), "exact", not bad)


#: what a record's values may be: a metric that cannot be negative, a share, a 0/1 outcome
NON_NEGATIVE = ("ade", "fde", "adv_ade", "adv_fde", "max_deviation_m")


def range_check(label: str, rows: Any, eps_m: float | None, shares: tuple[str, ...] = ()) -> Any:
    """Every value of ``rows`` in its range: distances >= 0, success 0 or 1, the ``shares``
    (planning columns) in [0, 1] or unmeasured, perturbations within the declared bound."""
    bad = []
    for c in rows.columns:
        v = rows[c].to_numpy(dtype=float)
        if c in NON_NEGATIVE and (v < 0).any():
            bad.append(f"{c} < 0")
        elif c == "success" and not np.isin(v, (0.0, 1.0)).all():
            bad.append("success not 0 or 1")
        elif c in shares and ((v < 0) | (v > 1)).any():
            bad.append(f"{c} outside [0, 1]")
    if eps_m is not None and "max_deviation_m" in rows.columns and (rows["max_deviation_m"].astype(float) > eps_m + 1e-6).any():
        bad.append(f"max_deviation_m > the bound {eps_m:g} m")
    return Check(f"{label}: every record value in its range", "in range", "; ".join(bad) or "in range", "exact", not bad)


def sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def shipped_weights(label: str, m: dict[str, Any], layout: Any, why: str,
                    passed_row: bool = True) -> tuple[Path | None, list[Any]]:
    """The card model ``m``'s weights file under ``layout.weights`` when it is there with the card's
    SHA-256 (else None), and the rows saying so (``why`` it must be shipped; ``passed_row``: a
    row for a matching hash too)."""
    path = layout.weights / f"{m['model_key']}.safetensors"
    if not m.get("weights_sha256") or not path.is_file():
        return None, [Check(f"{label}: weights {path.name} ({why})", m.get("weights_sha256"), "missing", "exact", False)]
    digest = sha256(path)
    ok = digest == m["weights_sha256"]
    row = [Check(f"{label}: weights SHA-256", m["weights_sha256"], digest, "exact", ok)] if passed_row or not ok else []
    return (path if ok else None), row


def _plain(x: Any) -> Any:
    """JSON's view of a value (tuples as lists), as a logged spec holds it."""
    return json.loads(json.dumps(x, default=str))


def reevaluate(entry: dict[str, Any], layout: Any, *, seeds: list[int] | None, sample: int | None,
               cache_dir: Path, device: str, progress: bool, draw: int = 0,
               say: Callable[[str], None] = lambda _: None, root: Path | None = None) -> list[Any]:
    """Step 1's configuration checks and step 3, for every model of the card (of ``seeds``, default
    all of the card's seeds: each must ship its weights)."""
    from trajrobust.checkpoint import CorruptCheckpoint  # torch: imported when a model is loaded
    from trajrobust.store.source import ExportSource

    models = entry["card"].get("models") or []
    if not models:
        return [Check("the card's models (weights by SHA-256)", "none listed", "-", "exact", False)]
    card_seeds = sorted(int(s_) for s_ in entry["seeds"])
    covered = sorted({int(m["seed"]) for m in models})
    if covered != card_seeds:
        return [Check("the card's models cover its seeds", card_seeds, covered, "exact", False)]
    foreign = [s_ for s_ in seeds or [] if s_ not in card_seeds]
    if foreign:
        return [Check(f"--seeds {foreign[0]}", f"the card's seeds {card_seeds}", "not a seed of the card", "exact", False)]
    todo = [m for m in models if int(m["seed"]) in (seeds or card_seeds)]
    source = ExportSource(layout.export)
    runs = source.cells([entry["dataset"]])
    runs = runs[runs["run_id"].astype(str).isin(entry["card"]["run_ids"])]
    out: list[Any] = []
    for m in todo:
        label = f"seed {m['seed']}, {m['train_attack']}"
        path, rows = shipped_weights(label, m, layout, "every seed ships its weights")
        out += rows
        if path is None:
            continue
        row = runs[(runs["model_key"].astype(str) == m["model_key"]) & (runs["defense"] == entry["defense"])
                   & (runs["seed"].astype(int) == int(m["seed"])) & (runs["train_attack"].astype(str) == m["train_attack"])]
        if len(row) != 1:
            out.append(Check(f"{label}: its one run among the card's in {layout.export}", m["model_key"],
                             f"{len(row)} runs: {', '.join(map(str, row['run_id']))}" if len(row) else "absent",
                             "exact", False))
            continue
        run_id = str(row["run_id"].iloc[0])
        say(f"{label}: re-evaluating")
        try:
            out += _reevaluate_one(entry, m, path, source.records(run_id), source.config(run_id), sample=sample,
                                   cache_dir=cache_dir, device=device, progress=progress, draw=draw, root=root)
        except CorruptCheckpoint as exc:  # weights of another network, or garbled: a failed check
            out.append(Check(f"{label}: weights load into the card's network", "loadable", str(exc), "exact", False))
    return out


_DATA: dict[tuple[str, ...], Any] = {}


def report_data(entry: dict[str, Any], export: Path) -> Any:
    """The report's data of the card's export (read once per export, however many steps ask): what
    the card's audit and certified bounds are checked against."""
    from trajrobust.report.load import load_report_data
    from trajrobust.store.source import ExportSource

    key = (str(export.resolve()), entry["dataset"], entry["preset"], entry["card"]["predictor"]["name"])
    if key not in _DATA:
        _DATA[key] = load_report_data(None, [key[1]], key[2], source=ExportSource(export), model=key[3])
    return _DATA[key]


def report_data_or_none(entry: dict[str, Any], export: Path) -> Any:
    """:func:`report_data`, or None where the export cannot be read (the checks of the card's
    numbers fail it, naming why)."""
    try:
        return report_data(entry, export)
    except (ValueError, FileNotFoundError):
        return None


def side_run_missing(label: str, what: str, export: Path, manifest_key: str | None = None) -> Any:
    """The failed row of a side run (audit, certify) of a card's model that the export does not hold
    (``what``: its run), or whose per-scenario records it does not hold (``manifest_key``: their map)."""
    if manifest_key is None:
        return Check(f"{label}: {what}", "present", "absent", "exact", False)
    return Check(f"{label} {what}: its per-scenario records in the export ('{manifest_key}' of {export.name}/"
                 "manifest.json)", "present", "missing (export it again with bench tables --export-runs)", "exact", False)


def rerun_shipped(label: str, m: dict[str, Any], layout: Any, why: str, doing: str, rerun: Callable[[Path], list[Any]],
                  say: Callable[[str], None] = lambda _: None) -> list[Any]:
    """A side run's model (audit, certify) again: its shipped weights checked (``why`` it must ship
    them), then ``rerun(weights)``; weights that do not load into the card's network fail a row."""
    from trajrobust.checkpoint import CorruptCheckpoint

    path, rows = shipped_weights(label, m, layout, why, passed_row=False)
    if path is None:
        return rows
    say(f"{label}: {doing}")
    try:
        return rows + rerun(path)
    except CorruptCheckpoint as exc:
        return rows + [Check(f"{label}: weights load into the card's network", "loadable", str(exc), "exact", False)]


def _runner(entry: dict[str, Any], m: dict[str, Any], *, cache_dir: Path, device: str, progress: bool,
            root: Path | None = None) -> Any:
    from trajrobust.runner import RunConfig, Runner

    preset, overrides = split_preset(entry["preset"])
    return Runner(RunConfig(dataset=entry["dataset"], root=root, preset=preset, overrides=overrides, seed=int(m["seed"]),
                            model=entry["card"]["predictor"]["name"], defense=entry["defense"],
                            train_attack=m["train_attack"] if m["train_attack"] != "none" else "ade",
                            test_attacks=[], cache_dir=cache_dir, device=device, progress=progress,
                            # the declared threshold; each scenario's re-evaluated success proves it
                            success_tau_m=float(entry["card"]["threat_model"]["success_tau_m"])))


def _configuration_checks(entry: dict[str, Any], m: dict[str, Any], runner: Any, logged: dict[str, Any]) -> list[Any]:
    """Dataset versions, model key, and threat model: the card's and the run's, re-created here."""
    from trajrobust.report.cards import threat_model
    from trajrobust.runkey import at_key_precision, run_key

    label = f"seed {m['seed']}, {m['train_attack']}"
    out = []
    declared = entry["card"]["training"]["dataset_version"] or {}
    for role in ("train", "val", "test"):
        here = runner.split(role).cache_key
        out.append(Check(f"{label}: dataset version ({role} split)", declared.get(role), here, "exact",
                         declared.get(role) == here))
    # the card's own compute (its kernels and threads): evaluation is portable, so a verifier on other
    # kernels (native, no AVX2, ARM) re-creates the card's key rather than its own machine's
    spec = runner.spec(entry["defense"], m["train_attack"])
    compute = (entry["card"].get("training") or {}).get("compute")
    if spec.compute is not None and spec.compute.startswith("cpu-"):
        spec = dataclasses.replace(spec, compute=compute or f"cpu-{runner.threads}t")
    key = run_key(spec, scope="model")
    out.append(Check(f"{label}: model key of the re-created configuration", m["model_key"], key, "exact",
                     key == m["model_key"]))
    # what the card declares, and what the run logged, must be the budget this configuration runs
    here = at_key_precision(_plain(threat_model(_plain(spec.__dict__))))
    for what, claimed in (("the card's declared", entry["card"]["threat_model"]),
                          ("the run's logged", threat_model((logged or {}).get("spec") or {}))):
        out.append(declared_check(f"{label}: {what} threat model is the configuration's", here,
                                  at_key_precision(_plain(claimed))))
    return out


def declared_check(what: str, here: dict[str, Any], claimed: dict[str, Any]) -> Any:
    """One row: a declared configuration (``claimed``) equals the re-created one (``here``), naming
    the fields that differ."""
    bad = sorted(k for k in set(here) | set(claimed) if here.get(k) != claimed.get(k))
    return Check(what + (f" (differs in {', '.join(bad)})" if bad else ""),
                 "; ".join(f"{k}={claimed.get(k)}" for k in bad) or "same",
                 "; ".join(f"{k}={here.get(k)}" for k in bad) or "same", "exact", not bad)


def _compare(label: str, want: Any, got: Any, ids: list[str], columns: list[str]) -> list[Any]:

    out = []
    for column in columns:
        if column not in got.columns:
            out.append(Check(f"{label}: {column}", "in the records", "not re-evaluated", "exact", False))
            continue
        a = want.loc[ids, column].astype(float).to_numpy()
        b = got.loc[ids, column].astype(float).to_numpy()
        with np.errstate(invalid="ignore"):  # the same infinite bound on both sides: no difference
            gap = np.where((np.isnan(a) & np.isnan(b)) | (a == b), 0.0, np.abs(a - b))
        gap = np.where(np.isnan(gap), np.inf, gap)  # NaN on one side only: a difference
        worst = int(np.argmax(gap))
        out.append(Check(f"{label}: {column}, {len(ids)} scenarios (mean; worst {ids[worst]})",
                         round(float(np.nanmean(a)), 6) if np.isfinite(a).any() else "nan",
                         round(float(np.nanmean(b)), 6) if np.isfinite(b).any() else "nan", "scenario",
                         bool(np.all(gap <= SCENARIO_TOLERANCE)), worst=float(gap.max())))
    return out


def _reevaluate_one(entry: dict[str, Any], m: dict[str, Any], weights: Path, records: Any, logged: dict[str, Any], *,
                    sample: int | None, cache_dir: Path, device: str, progress: bool, draw: int = 0,
                    root: Path | None = None) -> list[Any]:
    from trajrobust.api import ScenarioSet
    from trajrobust.checkpoint import load_weights
    from trajrobust.evaluate import attack_population, evaluate_attack, evaluate_benign
    from trajrobust.planning import record_columns
    from trajrobust.predictor import DefendedPredictor
    from trajrobust.settings import scoped, setting_budget
    from trajrobust.store.schema import TABLE_METRIC

    label = f"seed {m['seed']}, {m['train_attack']}"
    runner = _runner(entry, m, cache_dir=cache_dir, device=device, progress=progress, root=root)
    out = _configuration_checks(entry, m, runner, logged)
    if not all(c.ok for c in out):
        return out
    defense = runner.defense(entry["defense"])
    net = load_weights(runner._network(defense), weights, runner.device).eval()
    predictor = DefendedPredictor(net, defense)
    test, p = runner.split("test"), runner.preset
    by_id = {s.scenario_id: s for s in test.scenarios}
    ev = dict(batch_size=p.eval_batch_size, num_scales=p.model.num_scales, device=runner.device)
    key = {"verify": entry["defense"], "seed": int(m["seed"]), "train_attack": m["train_attack"], "draw": draw}

    def subset(ids: list[str]) -> Any:
        return ScenarioSet(**{**test.__dict__, "scenarios": [by_id[i] for i in ids]})

    benign = records[records["attack"] == "none"]
    every = [str(i) for i in benign["scenario_id"]]
    out.append(population_check(f"{label}: benign", every, [x.scenario_id for x in test.scenarios if x.has_future]))
    out.append(range_check(f"{label}: benign", benign[[c for c in ("ade", "fde") if c in benign.columns]], None))
    if not all(c.ok for c in out):
        return out
    ids = with_extremes(every, benign["ade"], sample_ids(every, sample, {**key, "attack": "none"}))
    if ids:
        got = evaluate_benign(predictor, subset(ids), progress=False, **ev).set_index("scenario_id")
        columns = [c for c in ("ade", "lateral", "longitudinal") if c in benign.columns]
        out += _compare(f"{label}: benign", benign.set_index("scenario_id"), got, ids, columns)
    attacks = sorted({str(a) for a in records["attack"]} - {"none"})
    expected = {scoped(a, s_) for a in {k.split(".")[-1] for k in attacks} for s_ in p.eval_settings}
    if set(attacks) != expected:
        out.append(Check(f"{label}: attacks and settings in the records", sorted(attacks), sorted(expected), "exact", False))
    planning = record_columns(p.planning)
    for attack_key in attacks:
        setting, attack = ("default", attack_key) if "." not in attack_key else attack_key.split(".", 1)
        mine = records[records["attack"] == attack_key]
        every = [str(i) for i in mine["scenario_id"]]
        drawn = attack_population(test, setting_budget(p.eval_attack, setting), int(m["seed"]))[0]
        out.append(population_check(f"{label}: {attack_key}", every, [test.scenarios[i].scenario_id for i in drawn]))
        metric = TABLE_METRIC[attack]
        checked = [c for c in (f"adv_{metric}", metric, "ade", "adv_ade", "success", "max_deviation_m", *planning)
                   if c in mine.columns]
        out.append(range_check(f"{label}: {attack_key}", mine[list(dict.fromkeys(checked))],
                               float(setting_budget(p.eval_attack, setting).eps_m), tuple(planning)))
        if not (out[-1].ok and out[-2].ok):
            continue
        ids = with_extremes(every, mine[f"adv_{metric}"],
                            sample_ids(every, sample, {**key, "attack": attack_key}))
        if not ids:
            continue
        budget = dataclasses.replace(setting_budget(p.eval_attack, setting), subset=None)
        got = evaluate_attack(predictor, subset(ids), attack, budget, seed=int(m["seed"]),
                              tau_m=float(runner.cfg.success_tau_m), progress=False, planning=p.planning,
                              **ev).records.set_index("scenario_id")
        missing = [c for c in planning if c not in mine.columns]
        if missing:  # an export from before the planning columns were kept: its rates cannot be checked
            out.append(Check(f"{label}: {attack_key}: planning columns in the export's records", "present",
                             f"missing ({missing[0]}, ...)", "exact", False))
        proofs = [c for c in ("success", "max_deviation_m") if c in mine.columns]
        if len(proofs) < 2:  # an export from before they were kept: the declared budget is not proven
            out.append(Check(f"{label}: {attack_key}: success and perturbation size in the export's records",
                             "present", "missing", "exact", False))
        out += _compare(f"{label}: {attack_key}", mine.set_index("scenario_id"), got, ids,
                        [f"adv_{metric}", metric] + proofs + [c for c in planning if c in mine.columns])
    return out
