"""The run key: one hash of everything that determines a result.

``run_key(spec, scope="model")`` covers what determines the trained weights (dataset and its cache
key, preset, seed, the predictor (``model``), its configuration and code version, defense and its configuration, train
attack (``none`` for defenses that do not train under one) and its budget, physical limits, label
fraction, and where it is computed: the device, and on a CPU the torch thread count);
``scope="result"`` adds the evaluation: the test attack and its budget, the success
threshold. Checkpoints are keyed by the model scope (testing on more attacks never retrains);
tracking and resumption use the result scope.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from trajrobust.hashing import stable_hash
from trajrobust.presets import OMITTABLE_TRAIN_FIELDS, compact_train_json
from trajrobust.registry import DEFAULT_PREDICTOR

KEY_SCHEMA = 2  # 2: the limits enter rounded (key_limits)

#: significant digits of a physical limit in a key. The limits are computed from the data, and two
#: CPUs (AVX2 against AVX-512 reductions) differ in the last bits (62.10671322821562 against
#: ...534 m/s^2 measured), so the unrounded values gave one configuration two keys.
LIMIT_DIGITS = 6


def key_limits(limits: dict[str, float]) -> dict[str, float]:
    """The limits as a key holds them: each rounded to :data:`LIMIT_DIGITS` significant digits."""
    return {k: float(f"{float(v):.{LIMIT_DIGITS}g}") for k, v in sorted(limits.items())}


def at_key_precision(value: Any) -> Any:
    """``value`` with every float in it (nested in dicts and lists) rounded as a key rounds limits, so
    two CPUs' last-bit differences compare equal and a real difference does not (cards.incomparable)."""
    if isinstance(value, bool) or value is None:
        return value
    if isinstance(value, float):
        return float(f"{value:.{LIMIT_DIGITS}g}")
    if isinstance(value, dict):
        return {k: at_key_precision(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [at_key_precision(v) for v in value]
    return value


def keyed_train(train: dict[str, Any], base: dict[str, Any], reads: tuple[str, ...] | None) -> dict[str, Any]:
    """The train block a stage's model key holds: the fields it ``reads`` as they are in ``train``
    (the resolved preset's, overrides included), every other field as in ``base`` (the named preset
    before any --set), so a field a stage does not read never changes its key, and without
    overrides the block is ``train`` itself (every key made before stages were keyed this way holds).
    ``reads`` None: all of ``train``. A field left out of a JSON (at its later-added default) stays out."""
    if reads is None:
        return dict(train)
    unknown = sorted(set(reads) - set(train) - set(base) - OMITTABLE_TRAIN_FIELDS)
    if unknown:
        raise ValueError(f"train_fields names no TrainConfig field: {', '.join(unknown)}")
    full = {**base, **({"aae_lr_scale": base["finetune_lr_scale"]} if "aae_lr_scale" not in base else {})}
    given = {**train, **({"aae_lr_scale": train["finetune_lr_scale"]} if "aae_lr_scale" not in train else {})}
    out = {k: v for k, v in full.items() if k not in reads}
    out.update({k: v for k, v in given.items() if k in reads})
    return compact_train_json({k: out[k] for k in sorted(out)})




@dataclass(frozen=True)
class RunSpec:
    dataset: str
    dataset_cache_keys: dict[str, str]  # split -> cache key (covers raw files / generator)
    preset: dict[str, Any]  # the resolved preset (Preset.to_json())
    seed: int
    model_code_version: str
    defense: str
    defense_config: dict[str, Any]
    train_attack: str  # "none" for defenses that ignore it
    train_budget: dict[str, Any] | None
    limits: dict[str, float]
    label_fraction: float = 1.0
    eval_budget: dict[str, Any] = field(default_factory=dict)
    success_tau_m: float = 0.5
    precision: str = "fp32"  # "bf16-autocast" when training used --amp
    # where the weights were computed: "cpu-1t" (CPU, torch threads), "cuda". Float reductions split
    # across threads add in another order, so two thread counts train two different models.
    compute: str | None = None
    model: str = DEFAULT_PREDICTOR  # the registered predictor (its code version is model_code_version)
    # where the limits come from (PhysicalLimits.source); reported, not keyed (the values are)
    limits_source: str = ""
    # the preset's train block as the model key holds it (:func:`keyed_train`); None = all of it
    keyed_train: dict[str, Any] | None = None


def run_key(spec: RunSpec, scope: str = "result", test_attack: str | None = None) -> str:
    """Hash of ``spec`` restricted to ``scope`` ("model" or "result"); see the module docstring."""
    preset = dict(spec.preset)
    model_part = {
        "schema": KEY_SCHEMA, "dataset": spec.dataset, "dataset_cache_keys": spec.dataset_cache_keys,
        "preset": {k: preset.get(k) for k in ("name", "sizes", "model", "train", "extra", "dataset_options")},
        "seed": spec.seed, "model_code_version": spec.model_code_version, "defense": spec.defense,
        "defense_config": spec.defense_config, "train_attack": spec.train_attack,
        "train_budget": spec.train_budget if spec.train_attack != "none" else None,
        "limits": key_limits(spec.limits), "label_fraction": spec.label_fraction,
    }
    if spec.keyed_train is not None:
        model_part["preset"]["train"] = spec.keyed_train
    if spec.model != DEFAULT_PREDICTOR:  # keeps every LaneGCN key as it was
        model_part["model"] = spec.model
    if spec.precision != "fp32":  # keeps every fp32 key as it was
        model_part["precision"] = spec.precision
    if spec.compute is not None:
        model_part["compute"] = spec.compute
    if scope == "model":
        return stable_hash(model_part)
    if scope != "result":
        raise ValueError(f"scope must be 'model' or 'result', not {scope!r}")
    result = {"model": model_part, "eval_budget": spec.eval_budget, "test_attack": test_attack,
              "success_tau_m": spec.success_tau_m, "eval_batch_size": None}
    if spec.keyed_train is not None:  # a result is of the preset as asked (its tables' label): the whole block
        result["train"] = preset.get("train")
    if "beat_constant_velocity" in preset:  # a cell made without the guard never stands for one made with it
        result["beat_constant_velocity"] = preset["beat_constant_velocity"]
    if "planning" in preset:  # a non-default lane rule (Preset.to_json leaves the default out)
        result["planning"] = preset["planning"]
    if "eval_settings" in preset:  # the settings every test attack is evaluated under
        result["eval_settings"] = preset["eval_settings"]
    return stable_hash(result)
