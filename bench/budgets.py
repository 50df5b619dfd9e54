"""Each defense's own training budget, chosen on validation per dataset (docs/BUDGETS.md).

A defense that fine-tunes the trained Original (adversarial training, SSAT's family, the
augmentations) is only as good as the budget it is trained at: the fine-tuning rate, adversarial
epochs, the train-time attack's iterations and restarts, a benign share of the loss. The study
(``scripts/budget_study.py``) chooses them on the validation split by the rule of docs/BUDGETS.md,
and the preset records the choice in ``Preset.defense_budgets``: dataset -> defense -> budget, where a
budget is ``{"set": ["train.FIELD=VALUE" | "train_attack.FIELD=VALUE", ...], "options": {...}}``.

A defense's cells are trained at its budget: its ``train`` / ``train_attack`` fields are set before
the user's ``--set`` (which still wins) and its options are defaults under the user's ``--option``.
The table itself stays out of every run key; each defense's resolved train block, train-time
budget and options are in its own spec, so its model key holds exactly the budget that trained it,
and every other defense's key is unchanged.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Mapping

#: the preset sections a budget may set: training, never the evaluation or the threat model
BUDGET_SECTIONS = ("train", "train_attack")


@dataclass(frozen=True)
class Budget:
    """One defense's training budget: preset overrides of ``BUDGET_SECTIONS`` and option defaults."""

    set: tuple[str, ...] = ()
    options: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        for item in self.set:
            name, eq, _ = str(item).partition("=")
            if not eq or name.split(".", 1)[0] not in BUDGET_SECTIONS or "." not in name:
                raise ValueError(f"a defense budget sets only {' / '.join(s + '.FIELD=VALUE' for s in BUDGET_SECTIONS)}, "
                                 f"got {item!r}")

    @classmethod
    def parse(cls, value: Any, where: str) -> "Budget":
        """A budget from its JSON form, naming ``where`` it came from in any error."""
        if isinstance(value, Budget):
            return value
        if not isinstance(value, Mapping) or set(value) - {"set", "options"}:
            raise ValueError(f"{where}: a budget is an object with 'set' (a list of FIELD=VALUE) and 'options', "
                             f"got {value!r}")
        sets, options = value.get("set", []), value.get("options", {})
        if not isinstance(sets, (list, tuple)) or not all(isinstance(s, str) for s in sets):
            raise ValueError(f"{where}: 'set' must be a list of FIELD=VALUE strings, got {sets!r}")
        if not isinstance(options, Mapping):
            raise ValueError(f"{where}: 'options' must be an object of defense options, got {options!r}")
        try:
            return cls(tuple(sets), dict(options))
        except ValueError as exc:
            raise ValueError(f"{where}: {exc}") from None

    def to_json(self) -> dict[str, Any]:
        return {"set": list(self.set), "options": dict(self.options)}

    def label(self) -> str:
        """A short human name: ``train.finetune_lr_scale=4, benign_weight=1.0`` (``preset`` if empty)."""
        parts = [*self.set, *(f"{k}={v}" for k, v in sorted(self.options.items()))]
        return ", ".join(parts) or "preset"


def budget_for(table: Mapping[str, Any], dataset: str, defense: str) -> Budget:
    """``defense``'s budget on ``dataset`` in a preset's ``defense_budgets`` (empty where none)."""
    if not isinstance(table, Mapping):
        raise ValueError(f"defense_budgets: an object of dataset -> defense -> budget, got {table!r}")
    per_dataset = table.get(dataset) or {}
    if not isinstance(per_dataset, Mapping):
        raise ValueError(f"defense_budgets[{dataset!r}]: an object of defense -> budget, got {per_dataset!r}")
    value = per_dataset.get(defense)
    return Budget() if value is None else Budget.parse(value, f"defense_budgets[{dataset!r}][{defense!r}]")


#: the budgets the study chose (docs/BUDGETS.md), per preset then dataset: written from
#: docs/budgets/<dataset>/chosen.json (a test keeps them equal). smoke and paper have none.
CHOSEN_BUDGETS: dict[str, dict[str, dict[str, dict[str, Any]]]] = {
    "quick": {"synthetic": {
        "standard-at": {"set": [], "options": {}},
        "ssat": {"set": [], "options": {}},
        "mixup-ssat": {"set": [], "options": {}},
        "unsup-ssat": {"set": [], "options": {}},
        "heuristic-aug": {"set": ["train.finetune_lr_scale=8"], "options": {}},
        "data-aug": {"set": [], "options": {}},
    }},
    "real": {"apolloscape": {
        "standard-at": {"set": ["train.finetune_lr_scale=16"], "options": {"benign_weight": 1.0}},
        "ssat": {"set": ["train.finetune_lr_scale=16"], "options": {"benign_weight": 1.0}},
        "mixup-ssat": {"set": ["train.finetune_lr_scale=16"], "options": {"benign_weight": 1.0}},
        "unsup-ssat": {"set": ["train.finetune_lr_scale=16"], "options": {"benign_weight": 1.0}},
        "heuristic-aug": {"set": ["train.finetune_lr_scale=4"], "options": {}},
        "data-aug": {"set": ["train.finetune_lr_scale=4"], "options": {}},
    }},
}
