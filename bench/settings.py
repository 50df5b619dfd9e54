"""The two named evaluation settings of every test attack (docs/THREAT_MODEL.md, "Evaluation settings").

- ``default``: the benchmark's attack, ``Preset.eval_attack`` as it is: the projected optimiser
  (ours), its settings chosen on validation per dataset, under the dataset's limits and the
  budget's ``over_limits`` rule;
- ``paper``: Zhang et al.'s attack as the SSAT paper ran it, on the same limits, bound, iterations,
  restarts and subset: his optimiser (``optimizer = "zhang"``: random start in the box, raw-gradient
  step, theta search) and his fixed limits (``over_limits = "strict"``: no per-scenario raise, a
  benign trace over the limits keeps its benign history).

A run evaluates each test attack under every setting of ``Preset.eval_settings``. The default
setting's metrics keep their names (``v1/<attack>/...``); another setting's go to the scope
``<setting>.<attack>`` (``v1/paper.ade/ade``), and its records carry ``attack = "paper.ade"`` and
``setting = "paper"``, so every report can tell them apart and the tables render each on its own.
"""

from __future__ import annotations

from dataclasses import fields, replace
from typing import Any

from trajrobust.overrides import apply_overrides, typed_value
from trajrobust.presets import AttackBudget, Preset

DEFAULT_SETTING = "default"
#: the fields of the paper setting's budget that are Zhang's attack whatever the preset says
PAPER_PINS = {"optimizer": "zhang", "over_limits": "strict", "feasibility": "joined", "sign_gradient": False,
              "gradient": "autograd", "eot_samples": 1}
EVAL_SETTINGS = (DEFAULT_SETTING, "paper")
SETTING_TITLES = {"default": "default setting (projected optimiser)",
                  "paper": "paper setting (Zhang et al.'s optimiser and fixed limits)"}


def setting_budget(eval_attack: AttackBudget, setting: str) -> AttackBudget:
    """The evaluation budget of ``setting`` derived from the preset's ``eval_attack``."""
    if setting == DEFAULT_SETTING:
        return eval_attack
    if setting == "paper":  # everything Zhang's attack fixes is pinned; a --set cannot change it
        return replace(eval_attack, **PAPER_PINS)
    raise ValueError(f"unknown evaluation setting {setting!r}; valid: {', '.join(EVAL_SETTINGS)}")


def scoped(attack: str, setting: str) -> str:
    """The name an attack's results go under in ``setting`` (``ade`` or ``paper.ade``)."""
    return attack if setting == DEFAULT_SETTING else f"{setting}.{attack}"


def split_scoped(name: str) -> tuple[str, str]:
    """``paper.ade`` -> (``paper``, ``ade``); ``ade`` -> (``default``, ``ade``)."""
    head, _, tail = name.partition(".")
    if tail and head in EVAL_SETTINGS and head != DEFAULT_SETTING:
        return head, tail
    return DEFAULT_SETTING, name


def for_dataset(preset: Preset, dataset: str, overrides: list[str] | None = None) -> Preset:
    """``preset`` with ``dataset``'s tuned attack settings (``Preset.dataset_attack``), then the
    ``--set`` overrides (which win, so a user's own choice is never replaced)."""
    overrides = list(overrides or [])
    # a --set of dataset_attack itself is read first, then the budgets' own --set values win
    table = apply_overrides(preset, [o for o in overrides if o.split("=", 1)[0] == "dataset_attack"]).dataset_attack
    if not isinstance(table, dict):
        raise ValueError(f"preset override dataset_attack: an object of dataset -> AttackBudget fields, got {table!r}")
    tuned = table.get(dataset) or {}
    if tuned:
        if not isinstance(tuned, dict):
            raise ValueError(f"dataset_attack[{dataset!r}]: an object of AttackBudget fields, got {tuned!r}")
        names = {f.name for f in fields(AttackBudget)}
        unknown = sorted(set(tuned) - names)
        if unknown:
            raise ValueError(f"dataset_attack[{dataset!r}]: AttackBudget has no field {', '.join(unknown)}")
        try:
            preset = replace(preset, eval_attack=replace(preset.eval_attack, **_typed_fields(preset.eval_attack, tuned)),
                             train_attack=replace(preset.train_attack, **_typed_fields(preset.train_attack, tuned)))
        except TypeError as exc:
            raise ValueError(f"dataset_attack[{dataset!r}]: {exc}") from None
    return apply_overrides(preset, overrides)


def _typed_fields(budget: AttackBudget, values: dict[str, Any]) -> dict[str, Any]:
    return {k: typed_value(budget, k, v, f"dataset_attack.{k}={v!r}") for k, v in values.items()}
