"""One benchmark run: data -> (cached) trained model of a defense -> benign and attacked evaluation.

``Runner`` holds what several runs share (the loaded splits, trained models by key), so the matrix
can reuse it; :func:`run` is the one-shot entry point behind ``bench run``.
"""

from __future__ import annotations

import inspect
import math
import os
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Callable

import numpy as np
import pandas as pd
import torch
from tqdm.auto import tqdm

from trajrobust.api import DatasetOptions, Defense, ScenarioSet
from trajrobust.budgets import BUDGET_SECTIONS, Budget, budget_for
from trajrobust.checkpoint import load_or_discard, round_weights, save_weights
from trajrobust.datasets.cache import load_split
from trajrobust.datasets.limits import parse_limits_rule
from trajrobust.evaluate import evaluate_attack, evaluate_benign, summarise_attack, summarise_benign
from trajrobust.hashing import stable_hash
from trajrobust.model.contract import runtime_check
from trajrobust.model.factory import build_predictor
from trajrobust.model.lanegcn import init_seed_everything, num_parameters
from trajrobust.predictor import DefendedPredictor
from trajrobust.presets import Preset, get_preset
from trajrobust.progress import bar_disabled
from trajrobust.registry import ATTACKS, DATASETS, DEFAULT_PREDICTOR, DEFENSES, MODELS, REFERENCE_DEFENSE
from trajrobust.runkey import RunSpec, keyed_train, run_key
from trajrobust.settings import for_dataset, scoped, setting_budget
from trajrobust.train import FitContext, check_beats_cv, read_epoch_logs, validation_metrics
from trajrobust import cachepaths, kernels

PAPER_ATTACKS = ("ade", "lateral", "longitudinal")


def parse_test_attacks(value: str | list[str], option: str = "--test-attack") -> list[str]:
    """``all`` -> the paper's three, ``none`` -> benign only, else a comma list of names. An empty
    item (``ade,,lateral``, a typo) and ``none`` beside names are refused, never silently dropped."""
    names = value if isinstance(value, list) else [v.strip() for v in value.split(",")]
    if "" in names or ("none" in names and len(names) > 1):
        why = "an empty item" if "" in names else "'none' (benign only) beside attack names"
        raise ValueError(f"{option} {value!r}: {why}; give NAME[,NAME...], all or none (bench list attacks)")
    out: list[str] = []
    for n in names:
        if n == "all":
            out += [a for a in PAPER_ATTACKS if a not in out]
        elif n == "none":
            continue
        else:
            ATTACKS.entry(n)  # clear error listing the valid ones
            if n not in out:
                out.append(n)
    return out


@dataclass
class RunConfig:
    dataset: str = "synthetic"
    root: Path | None = None
    model: str = DEFAULT_PREDICTOR  # the predictor (bench list models)
    defense: str = REFERENCE_DEFENSE
    train_attack: str = "ade"
    test_attacks: list[str] = field(default_factory=lambda: list(PAPER_ATTACKS))
    preset: str = "quick"
    seed: int = 0
    device: str = "cpu"
    cache_dir: Path = field(default_factory=cachepaths.default_cache_dir)
    export_dir: Path | None = None
    label_fraction: float | None = None  # None = the preset's
    on_error: str = "raise"
    split_names: tuple[str, str, str] | None = None  # (train, val, test) folder names of the dataset
    defense_options: dict[str, Any] = field(default_factory=dict)
    success_tau_m: float = 0.5
    progress: bool = True
    threads: int | None = None  # None = the preset's fixed torch thread count
    overrides: list[str] = field(default_factory=list)  # preset overrides, e.g. ["train.epochs=6"]
    amp: bool = False  # mixed precision (bfloat16) for training steps on CUDA; off by default


@dataclass
class RunResult:
    config: RunConfig
    model_key: str
    result_key: str
    train_attack: str
    benign: dict[str, Any]
    attacks: dict[str, dict[str, float]]
    records: pd.DataFrame
    num_parameters: int
    wall_seconds: float
    train_seconds: float
    limits: dict[str, float]
    exports: dict[str, dict[str, np.ndarray]] = field(default_factory=dict)
    spec: RunSpec | None = None
    training: list[dict[str, Any]] = field(default_factory=list)  # this model's per-epoch stage metrics
    trained_weights: dict[str, Path] = field(default_factory=dict)  # model key -> weights trained by this run


class Runner:
    """Loads a dataset once and trains/loads models by their model key."""

    def __init__(self, cfg: RunConfig):
        DATASETS.entry(cfg.dataset)
        MODELS.entry(cfg.model)  # an unknown predictor lists the valid ones
        tau = cfg.success_tau_m
        if isinstance(tau, bool) or not isinstance(tau, (int, float)) or not math.isfinite(tau) or tau <= 0:
            raise ValueError(f"success_tau_m (--tau) must be a finite number of metres > 0, got {tau!r}")
        self.cfg = cfg
        self.preset: Preset = for_dataset(get_preset(cfg.preset), cfg.dataset, cfg.overrides)
        self.threads = int(cfg.threads or self.preset.torch_threads)
        torch.set_num_threads(self.threads)
        self.device = torch.device(cfg.device)
        if self.device.type == "cpu":
            kernels.warn_once()  # why this run's keys are apart, if they are (also under --quiet)
        if self.device.type == "cuda" and not torch.cuda.is_available():
            raise RuntimeError("--device cuda was asked for, but torch sees no CUDA device")
        if self.device.type == "cpu":
            # CPU kernels PyTorch marks non-deterministic (indexing backward, index_put accumulate)
            # take their ordered versions, for plugin models too (docs/DETERMINISM.md)
            torch.use_deterministic_algorithms(True, warn_only=True)
        self.cache_dir = Path(cfg.cache_dir)
        check_writable_dir(self.cache_dir, "--cache-dir")
        ds_cls = DATASETS.get(cfg.dataset)
        splits = cfg.split_names or getattr(ds_cls, "default_splits", None) or ("train", "val", "test")
        sizes = self.preset.sizes
        if cfg.dataset == "synthetic" and "synthetic_sizes" in self.preset.extra:
            sizes = self.preset.extra["synthetic_sizes"]
        self.split_names = splits
        use_reference, percentile = parse_limits_rule(self.preset.limits)
        self.opts = DatasetOptions(root=Path(cfg.root) if cfg.root else None, seed=0,
                                   sizes={splits[0]: sizes["train"], splits[1]: sizes["val"], splits[2]: sizes["test"]},
                                   on_error=cfg.on_error, cache_dir=self.cache_dir,
                                   limits_percentile=percentile, reference_limits=use_reference,
                                   extra={"num_scales": 6, **self.preset.dataset_options})
        self._sets: dict[str, ScenarioSet] = {}
        self.trained_now: dict[str, Path] = {}  # models trained (not loaded) since run() began
        self.on_epoch: Callable[[dict[str, Any]], None] | None = None  # called with each epoch_log row
        self._models: dict[str, torch.nn.Module] = {}
        self.epoch_log: list[dict[str, Any]] = []

    # -- data ---------------------------------------------------------------------------------
    def split(self, role: str) -> ScenarioSet:
        """role: train | val | test."""
        if role not in self._sets:
            name = self.split_names[("train", "val", "test").index(role)]
            s = load_split(self.cfg.dataset, name, self.opts)
            if role == "train":
                s = hide_labels(s, self.label_fraction, self.cfg.seed)
            self._sets[role] = s
        return self._sets[role]

    @property
    def label_fraction(self) -> float:
        return self.preset.label_fraction if self.cfg.label_fraction is None else float(self.cfg.label_fraction)

    # -- keys ---------------------------------------------------------------------------------
    def effective_train_attack(self, defense: str, train_attack: str) -> str:
        cls = DEFENSES.get(defense)
        if train_attack not in ("none", "all"):
            ATTACKS.entry(train_attack)  # a typo is an error even where the defense ignores it
        if not cls.uses_train_attack:
            return "none"
        if train_attack in ("none", "all"):
            raise ValueError(f"defense {defense!r} trains under one attack: give --train-attack NAME "
                             f"(one of {', '.join(ATTACKS.names())})")
        ATTACKS.entry(train_attack)
        return train_attack

    def budget(self, defense: str) -> Budget:
        """``defense``'s training budget on this dataset (``Preset.defense_budgets``; empty where none)."""
        return budget_for(self.preset.defense_budgets, self.cfg.dataset, defense)

    def preset_for(self, defense: str, user_overrides: bool = True) -> Preset:
        """The preset ``defense`` trains under: its budget's ``train``/``train_attack`` fields, then the
        user's ``--set`` (which wins); the preset itself where it has no budget."""
        budget = self.budget(defense)
        if not budget.set:
            return self.preset if user_overrides else for_dataset(get_preset(self.cfg.preset), self.cfg.dataset)
        named = replace(get_preset(self.cfg.preset), defense_budgets=self.preset.defense_budgets)
        return for_dataset(named, self.cfg.dataset, [*budget.set, *(self.cfg.overrides if user_overrides else [])])

    def spec(self, defense: str, train_attack: str, options: dict[str, Any] | None = None) -> RunSpec:
        ta = self.effective_train_attack(defense, train_attack)
        d = self.defense(defense, options)
        test = self.split("test")
        trains = self.preset_for(defense)
        resolved = {**self.preset.to_json(), **{k: v for k, v in trains.to_json().items() if k in BUDGET_SECTIONS}}
        return RunSpec(
            dataset=self.cfg.dataset,
            dataset_cache_keys={r: self.split(r).cache_key for r in ("train", "val", "test")},
            preset=resolved, seed=self.cfg.seed, model=self.cfg.model,
            model_code_version=MODELS.get(self.cfg.model).code_version,
            defense=defense, defense_config=d.config(), train_attack=ta,
            train_budget=trains.train_attack.to_json() if ta != "none" else None,
            limits=test.limits.as_dict(), limits_source=test.limits.source, label_fraction=self.label_fraction,
            eval_budget=self.preset.eval_attack.to_json(), success_tau_m=self.cfg.success_tau_m,
            precision="bf16-autocast" if self.cfg.amp and self.device.type == "cuda" else "fp32",
            compute=kernels.compute_tag(self.threads) if self.device.type == "cpu" else self.device.type,
            keyed_train=self._keyed_train(defense, resolved))

    def _keyed_train(self, defense: str, resolved: dict[str, Any]) -> dict[str, Any] | None:
        """The train block of ``defense``'s model key (runkey.keyed_train): None where it reads every
        field or nothing is overridden (the key is then the whole block, as it always was)."""
        reads = DEFENSES.get(defense).train_fields
        if reads is None:
            return None
        base = self.preset_for(defense, user_overrides=False).to_json()["train"] \
            if self.cfg.overrides else resolved["train"]
        block = keyed_train(resolved["train"], base, reads)  # also checks the names, overrides or not
        return None if block == resolved["train"] else block

    def _defense_options(self, defense: str) -> dict[str, Any]:
        return self.cfg.defense_options if defense == self.cfg.defense else {}

    def defense(self, name: str, options: dict[str, Any] | None = None):
        """An instance of defense ``name``; options default to the command line's for its defense."""
        # the budget's options are defaults under the user's (or the caller's) own
        opts = {**self.budget(name).options, **(self._defense_options(name) if options is None else options)}
        cls = DEFENSES.get(name)
        valid = [p for p in inspect.signature(cls).parameters.values()
                 if p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY)]
        unknown = sorted(set(opts) - {p.name for p in valid})
        if unknown and not any(p.kind == p.VAR_KEYWORD for p in inspect.signature(cls).parameters.values()):
            listed = ", ".join(f"{p.name} (default {p.default!r})" for p in valid) or "none"
            raise ValueError(f"defense {name!r} has no option {', '.join(map(repr, unknown))}; its options: {listed}")
        try:
            return cls(**opts)
        except TypeError as exc:
            raise ValueError(f"bad option for defense {name!r}: {exc}") from None

    # -- models -------------------------------------------------------------------------------
    def model(self, defense: str, train_attack: str, options: dict[str, Any] | None = None) -> torch.nn.Module:
        """The trained model of ``defense`` (from the cache when its model key is there)."""
        spec = self.spec(defense, train_attack, options)
        key = run_key(spec, scope="model")
        if key in self._models:
            return self._models[key]
        d = self.defense(defense, options)
        work = cachepaths.model_dir(self.cache_dir, key)
        final = cachepaths.model_weights(self.cache_dir, key)
        model = self._network(d)  # filled from the cache, or with the trained weights below
        if not load_or_discard(model, final, self.device, warn=tqdm.write):
            init_seed_everything(self.cfg.seed)
            ctx = FitContext(
                preset=self.preset_for(defense), train_set=self.split("train"), val_set=self.split("val"), device=self.device,
                seed=self.cfg.seed, work_dir=work, build_model=lambda: self._fresh_network(d),
                benign_model=lambda: self._copy(REFERENCE_DEFENSE, {}), trained=self._copy,
                train_attack=ATTACKS.get(spec.train_attack)() if spec.train_attack != "none" else None,
                train_budget=self.preset_for(defense).train_attack, options=d.config(),
                progress=self.cfg.progress, log=self._log, amp=self.cfg.amp)
            trained = d.fit(ctx)
            model.load_state_dict(trained.state_dict())
            dtype = self.preset.model.weights_dtype  # judged, evaluated and shipped as that file holds it
            round_weights(model, dtype).eval()
            self._judge(defense, options, key, model, cached=None)  # before it is saved as done
            save_weights(model, final, {"model_key": key, "defense": defense, "train_attack": spec.train_attack,
                                        "spec": spec.__dict__, "weights_dtype": dtype}, dtype=dtype)
            self.trained_now[key] = final
        else:
            model.eval()
            self._judge(defense, options, key, model, cached=final)
        self._models[key] = model
        return model

    def _judge(self, defense: str, options: dict[str, Any] | None, key: str, model: torch.nn.Module,
               cached: Path | None) -> None:
        """Every model a run uses, trained now or loaded from the cache, must beat constant velocity
        on validation (the preset's ``beat_constant_velocity``): a model cached by a run that opted
        out, or by a plugin whose stages log no validation, is judged here all the same."""
        if not self.preset.beat_constant_velocity:
            return
        metrics = validation_metrics(DefendedPredictor(model, self.defense(defense, options)), self.split("val"),
                                     self.preset.eval_batch_size, self.preset.model.num_scales, self.device)
        check_beats_cv(self.preset, f"{defense} (model {key})", metrics, cached=cached, what="model")

    def _fresh_network(self, defense: Defense) -> torch.nn.Module:
        """A new network of ``defense`` whose initial weights depend only on (seed, its model_kind),
        never on what was trained before it in this process (a dependency trained on demand draws
        random numbers too)."""
        key = {"init": self.cfg.seed, "kind": defense.model_kind}
        if self.cfg.model != DEFAULT_PREDICTOR:  # the default predictor's draws stay those of every earlier run
            key["model"] = self.cfg.model
        init_seed_everything(int(stable_hash(key), 16) % (2**31))
        return self._network(defense)

    def _network(self, defense: Defense) -> torch.nn.Module:
        t = self.split("train")
        predictor = build_predictor(self.preset.model, t.t_hist, t.t_fut, self.cfg.model)
        return defense.build_network(predictor, self.preset.model, t.t_hist, t.t_fut).to(self.device)

    def _copy(self, defense: str, options: dict[str, Any]) -> torch.nn.Module:
        """A fresh copy of another defense's trained model (callers fine-tune it)."""
        src = self.model(defense, "none", options)
        m = self._fresh_network(self.defense(defense, options))
        m.load_state_dict(src.state_dict())
        return m

    def _note(self, line: str) -> None:
        if self.cfg.progress:  # a plain line: beside the bars on a terminal, alone in a log
            tqdm.write(line)

    def _log(self, stage: str, metrics: dict[str, float], step: int) -> None:
        self.epoch_log.append({"stage": stage, "epoch": step, **metrics})
        if self.on_epoch is not None:  # e.g. store.LiveMetrics: the epoch's metrics to MLflow now
            self.on_epoch(self.epoch_log[-1])

    # -- evaluation -----------------------------------------------------------------------------
    def run(self, defense: str | None = None, train_attack: str | None = None,
            test_attacks: list[str] | None = None) -> RunResult:
        t0 = time.time()
        self.epoch_log = []
        self.trained_now = {}
        defense = defense or self.cfg.defense
        train_attack = train_attack or self.cfg.train_attack
        test_attacks = self.cfg.test_attacks if test_attacks is None else test_attacks
        spec = self.spec(defense, train_attack)
        model = self.model(defense, train_attack)
        train_seconds = time.time() - t0
        predictor = DefendedPredictor(model, self.defense(defense))
        test = self.split("test")
        ev = dict(batch_size=self.preset.eval_batch_size, num_scales=self.preset.model.num_scales, device=self.device,
                  progress=self.cfg.progress)
        # the contract's cheap checks first: a run that cannot be measured is not a result
        runtime_check(predictor, test, num_modes=self.preset.model.num_modes, num_scales=self.preset.model.num_scales,
                      device=self.device)
        self._note(f"evaluating {defense} on the {len(test)} test scenarios: benign, then {len(test_attacks)} attack(s)")
        benign_rec = evaluate_benign(predictor, test, **ev)
        bad = benign_rec[~np.isfinite(benign_rec["ade"].to_numpy(dtype=float))]
        if len(bad):  # a NaN result must never be stored as a finished run
            raise RuntimeError(f"{defense} ({spec.train_attack}): benign ADE is not finite on {len(bad)} of "
                               f"{len(benign_rec)} test scenarios (first {bad['scenario_id'].iloc[0]}); the model "
                               f"or the data is broken, nothing is reported")
        recs = [benign_rec]
        attacks: dict[str, dict[str, float]] = {}
        exports: dict[str, dict[str, np.ndarray]] = {}
        for name in tqdm(test_attacks, desc="test attacks", disable=bar_disabled(self.cfg.progress and len(test_attacks) > 1),
                         leave=False):
            for setting in self.preset.eval_settings:  # the default setting, then the paper's
                key = scoped(name, setting)
                self._note(f"attacking: {name}, {setting} setting")
                out = evaluate_attack(predictor, test, name, setting_budget(self.preset.eval_attack, setting),
                                      seed=self.cfg.seed, tau_m=self.cfg.success_tau_m, planning=self.preset.planning,
                                      **ev)
                rec = out.records.assign(attack=key, setting=setting) if len(out.records) else out.records
                if rec.empty and out.counts.get("usable"):
                    tqdm.write(f"warning: {key}: no test scenario attacked: {out.counts['over_limits']} of "
                               f"{out.counts['usable']} benign traces break the limits ({test.limits.source}) and "
                               f"over_limits={setting_budget(self.preset.eval_attack, setting).over_limits!r} "
                               f"leaves them out")
                attacks[key] = summarise_attack(rec, key, out.seconds, self.preset.planning, out.counts)
                recs.append(rec)
                exports[key] = out.arrays
        return RunResult(config=self.cfg, model_key=run_key(spec, "model"),
                         result_key=run_key(spec, "result", ",".join(test_attacks)),
                         train_attack=spec.train_attack, benign=summarise_benign(benign_rec), attacks=attacks,
                         records=pd.concat(recs, ignore_index=True), num_parameters=num_parameters(model),
                         wall_seconds=time.time() - t0, train_seconds=train_seconds,
                         limits=test.limits.as_dict(), exports=exports, spec=spec,
                         training=read_epoch_logs(cachepaths.model_dir(self.cache_dir, run_key(spec, "model"))),
                         trained_weights=dict(self.trained_now))


def check_writable_dir(path: Path, what: str, problem: str = "not a writable folder") -> None:
    """Create ``path`` if needed and check a file can be written in it, before any work is done;
    the error names ``what`` (the option), the path and ``problem``."""
    if path.exists() and not path.is_dir():
        raise RuntimeError(f"{what} {path}: is a file, not a folder")
    try:
        path.mkdir(parents=True, exist_ok=True)
        probe = path / f".write-test-{os.getpid()}"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as exc:
        raise RuntimeError(f"{what} {path}: {problem} ({exc.strerror or exc})") from None


def hide_labels(s: ScenarioSet, fraction: float, seed: int) -> ScenarioSet:
    """Keep a seeded ``fraction`` of the semantic labels of a training split, hide the rest."""
    if fraction >= 1.0:
        return s
    rng = np.random.default_rng(10_000 + seed)
    keep = rng.random(len(s.scenarios)) < fraction
    scen = [x if k else replace(x, lat_label=-1, headway_s=float("nan")) for x, k in zip(s.scenarios, keep)]
    return replace(s, scenarios=scen)


def run(cfg: RunConfig) -> RunResult:
    return Runner(cfg).run()
