"""A row of ``bench verify``'s table (:class:`Check`) and the tolerances each number is judged by
(:data:`TOLERANCES`). :mod:`trajrobust.verify` and the re-evaluations it runs
(:mod:`trajrobust.reevaluate`, ``reevaluate_audit``, ``reevaluate_certified``) all write these rows,
so they live below all four.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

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


@dataclass
class Check:
    """One row: a number, the card's value, the re-run's, the tolerance it is judged by, pass or fail."""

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


def close(a: Any, b: Any, tol: float) -> bool:
    if isinstance(a, (int, float)) and isinstance(b, (int, float)) and not isinstance(a, bool):
        # the same infinite bound on both sides (a certified bound N cannot give) is equal
        return a == b or (math.isnan(a) and math.isnan(b)) or abs(float(a) - float(b)) <= tol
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


def block_checks(card: dict[str, Any], rebuilt: dict[str, Any], path: str, what: str, passed: str) -> list[Check]:
    """A card's block (audit, certified) against the one ``what`` gives: one passed row named
    ``passed``, or a failed row per number that differs, named by its path."""
    diffs = diff_leaves(card, rebuilt, path)
    if not diffs:
        return [Check(f"{passed} = {what}", "all", "all equal", "card", True)]
    return [Check(f"{p} = {what}", a, b, "card", False) for p, a, b in diffs]


def split_preset(label: str) -> tuple[str, list[str]]:
    """``quick`` -> (quick, []); ``smoke[train.epochs=6,sizes.train=40]`` -> (smoke, [the overrides])."""
    if "[" not in label:
        return label, []
    name, rest = label.split("[", 1)
    return name, [x for x in rest.rstrip("]").split(",") if x]
