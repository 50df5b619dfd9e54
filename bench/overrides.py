"""``--set FIELD=VALUE``: a preset with some fields replaced, each value typed against the field."""

from __future__ import annotations

from dataclasses import fields, replace
from typing import Any

from trajrobust.presets import Preset


def apply_overrides(preset: Preset, items: list[str]) -> Preset:
    """``["train.epochs=6", "sizes.train=400", "eval_attack.iterations=10"]`` -> a new preset.

    Values are JSON (``null`` for None). The resolved preset is part of the run key, so an
    overridden run never reuses a model trained under other settings.
    """
    import json

    for item in items:
        if "=" not in item:
            raise ValueError(f"preset override needs KEY=VALUE, got {item!r}")
        key, raw = item.split("=", 1)
        try:
            value = json.loads(raw)
        except json.JSONDecodeError:
            value = raw
        parts = key.split(".")
        if parts[0] == "sizes" and len(parts) == 2:
            if parts[1] not in ("train", "val", "test"):
                raise ValueError(f"preset override {key!r}: sizes has train, val and test, not {parts[1]!r}")
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"preset override {item!r}: a size is a positive whole number of scenarios")
            preset = replace(preset, sizes={**preset.sizes, parts[1]: value})
            continue
        if len(parts) == 1 and hasattr(preset, parts[0]):
            preset = replace(preset, **{parts[0]: typed_value(preset, parts[0], value, item)})
            continue
        if len(parts) == 2 and parts[0] in ("model", "train", "eval_attack", "train_attack", "planning"):
            sub = getattr(preset, parts[0])
            if not hasattr(sub, parts[1]):
                valid = ", ".join(f.name for f in fields(sub))
                raise ValueError(f"preset override {key!r}: {parts[0]} has no field {parts[1]!r} (it has: {valid})")
            preset = replace(preset, **{parts[0]: replace(sub, **{parts[1]: typed_value(sub, parts[1], value, item)})})
            continue
        raise ValueError(f"preset override {key!r}: unknown field")
    return preset


def typed_value(obj: Any, name: str, value: Any, item: str) -> Any:
    """``value`` checked against the type of the field it replaces (ints for ints, numbers for
    floats, lists for tuples; ``null`` only where the field may be None), as that type."""
    current = getattr(obj, name)
    annotation = str(next((f.type for f in fields(obj) if f.name == name), ""))
    if value is None:
        if current is None or "None" in annotation:
            return None
        raise ValueError(f"preset override {item!r}: {name} cannot be null")
    if current is None:
        return value
    def fail(kind: str) -> ValueError:
        return ValueError(f"preset override {item!r}: {name} takes {kind}, got {value!r}")
    if isinstance(current, bool):
        if not isinstance(value, bool):
            raise fail("true or false")
        return value
    if isinstance(current, int):
        if isinstance(value, bool) or not isinstance(value, int):
            raise fail("a whole number")
        return value
    if isinstance(current, float):
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise fail("a number")
        return float(value)
    if isinstance(current, str):
        if not isinstance(value, str):
            raise fail("a string")
        return value
    if isinstance(current, tuple):
        if not isinstance(value, (list, tuple)):
            raise fail("a list, e.g. [4,5]")
        return tuple(value)
    if isinstance(current, dict) and not isinstance(value, dict):
        raise fail("an object, e.g. {\"k\": 1}")
    return value
