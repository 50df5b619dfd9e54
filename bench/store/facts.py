"""What the reports know about each defense: its :meth:`trajrobust.api.Defense.facts`, read from
the runs (every cell logs them as the tag ``trajrobust.defense_facts``), so a report rebuilt from a
store or an export shows a plugin's label, paper and table rows without the plugin installed.
Runs logged before the tag existed fall back to the installed registry, then to plain defaults."""

from __future__ import annotations

import json
from typing import Any, Iterable

import pandas as pd

from trajrobust.registry import DEFENSES

#: the runs-frame column (and, prefixed, the MLflow tag) that carries a defense's facts
FACTS_COLUMN = "defense_facts"


def default_facts(name: str) -> dict[str, Any]:
    """A defense nothing is known about: its name as label, after the paper's rows, in Table 2."""
    return {"label": name, "paper": None, "uses_labels": False, "uses_train_attack": False, "starts_from": [],
            "paper_order": None, "in_table2": True, "without_at": None, "in_at_tables": False, "helper": False}


def registry_facts(name: str) -> dict[str, Any]:

    if name in DEFENSES:
        return {**default_facts(name), **DEFENSES.get(name).facts()}
    return default_facts(name)


def facts_from_runs(*frames: pd.DataFrame) -> dict[str, dict[str, Any]]:
    """defense -> its facts, from the latest run of it that logged them (else the registry's)."""
    logged: dict[str, dict[str, Any]] = {}
    names: set[str] = set()
    for runs in frames:
        if runs is None or not len(runs) or "defense" not in runs:
            continue
        names |= set(map(str, runs["defense"]))
        if FACTS_COLUMN not in runs:
            continue
        order = runs.sort_values("end_time", kind="mergesort") if "end_time" in runs else runs
        for d, text in zip(order["defense"], order[FACTS_COLUMN]):
            if isinstance(text, str) and text:
                try:
                    got = json.loads(text)
                except json.JSONDecodeError:
                    raise ValueError(f"defense {d!r}: its runs' {FACTS_COLUMN} tag is not JSON") from None
                if not isinstance(got, dict):
                    raise ValueError(f"defense {d!r}: its runs' {FACTS_COLUMN} tag is not a JSON object")
                logged[str(d)] = {**default_facts(str(d)), **got}
    return {d: logged.get(d) or registry_facts(d) for d in sorted(names)}


class Facts:
    """The facts of the defenses in one report, with the questions the tables ask of them."""

    def __init__(self, by_name: dict[str, dict[str, Any]]) -> None:
        self.by_name = dict(by_name)

    def of(self, defense: str) -> dict[str, Any]:
        return self.by_name.get(defense) or registry_facts(defense)

    def label(self, defense: str) -> str:
        return str(self.of(defense)["label"] or defense)

    def uses_train_attack(self, defense: str) -> bool:
        return bool(self.of(defense)["uses_train_attack"])

    def sort_key(self, defense: str) -> tuple[bool, int, str]:
        """The paper's rows first, in its order, then the others by name."""
        place = self.of(defense)["paper_order"]
        return (place is None, place or 0, defense)

    def order(self, defenses: Iterable[str]) -> list[str]:
        """``defenses`` in :meth:`sort_key` order, each once, helper models left out."""
        return sorted((d for d in dict.fromkeys(defenses) if not self.of(d)["helper"]), key=self.sort_key)

    def table2_rows(self, defenses: Iterable[str]) -> list[str]:
        return [d for d in self.order(defenses) if self.of(d)["in_table2"]]

    def at_rows(self, defenses: Iterable[str]) -> list[str]:
        return [d for d in self.order(defenses) if self.of(d)["in_at_tables"] and self.of(d)["without_at"]]

    def without_at(self, defense: str) -> str | None:
        return self.of(defense)["without_at"]
