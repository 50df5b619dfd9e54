"""The grid of ``bench matrix``: defenses x train attacks x seeds, and the order cells depend on each other.

Defenses that train under an attack (``standard-at``, ``ssat``, ``mixup-ssat``, ``unsup-ssat``) get one
cell per train attack; the others one cell per seed with train attack ``none``. ``all`` defenses =
the paper's nine plus ``ssat-benign``, the shared benign AAE model whose cells are the "without AT"
column of SSAT and Unsup-SSAT in Tables 3-5.

``original`` is every defense's starting point and ``ssat-benign`` that of the SSAT family: a cell
starts once the cells (same seed) that train the models it starts from have ended.
"""

from __future__ import annotations

from dataclasses import dataclass

from trajrobust import store
from trajrobust.registry import DEFENSES

PAPER_DEFENSES = ("original", "train-smoothing", "test-smoothing", "heuristic-aug", "data-aug", "standard-at", "ssat",
                  "mixup-ssat", "unsup-ssat")
HELPER_DEFENSES = ("ssat-benign",)  # "without AT" of SSAT / Unsup-SSAT (Tables 3-5)
ALL_DEFENSES = PAPER_DEFENSES + HELPER_DEFENSES
PAPER_TRAIN_ATTACKS = ("ade", "lateral", "longitudinal")
EXECUTORS = ("auto", "sequential", "process", "submitit")


# ---------------------------------------------------------------------------------------------
# The grid

@dataclass(frozen=True, order=True)
class Cell:
    seed: int
    defense: str
    train_attack: str  # "none" for defenses that do not train under an attack

    @property
    def name(self) -> str:
        return store.run_name_of(self.defense, self.train_attack, self.seed)


def _comma_items(value: str, empty_item: str) -> list[str]:
    """The non-empty items of a comma list. An empty item among several ("a,,b", "a,") is a typo,
    not a shorter list: ValueError(``empty_item``). A lone empty string gives []."""
    items = [v.strip() for v in value.split(",")]
    if len(items) > 1 and not all(items):
        raise ValueError(empty_item)
    return [v for v in items if v]


def parse_list(value: str | list[str], everything: tuple[str, ...], kind: str, valid: list[str]) -> list[str]:
    """``all`` -> ``everything``; else a comma list, each checked against ``valid`` (order kept)."""
    names = value if isinstance(value, list) else _comma_items(
        value, f"empty {kind} name in {value!r}: give NAME[,NAME...] without empty items")
    out: list[str] = []
    for n in names:
        for m in (everything if n == "all" else (n,)):
            if m not in valid:
                raise ValueError(f"unknown {kind} {m!r}; valid: {', '.join(valid)}")
            if m not in out:
                out.append(m)
    if not out:
        raise ValueError(f"no {kind} given")
    return out


def parse_seeds(value: str | list[int]) -> list[int]:
    """``0`` | ``0,1,2`` | ``0-4`` (inclusive)."""
    if isinstance(value, list):
        return sorted(set(int(v) for v in value))
    seeds: set[int] = set()
    parts = _comma_items(str(value), f"--seeds: empty item in {value!r}: give 0 | 0,1,2 | 0-4 without empty items")
    for part in parts:
        try:
            a, _, b = part.partition("-")
            seeds.update(range(int(a), int(b) + 1) if b else [int(a)])
        except ValueError:
            raise ValueError(f"--seeds: {part!r} is not a seed or a range like 0-4") from None
    if not seeds:
        raise ValueError("--seeds: no seed given")
    return sorted(seeds)


def uses_train_attack(defense: str) -> bool:

    return bool(DEFENSES.get(defense).uses_train_attack)


def expand_grid(defenses: list[str], train_attacks: list[str], seeds: list[int]) -> list[Cell]:
    """Every cell, in (seed, defense order, train attack order)."""
    cells = []
    for seed in seeds:
        for d in defenses:
            for ta in (train_attacks if uses_train_attack(d) else ["none"]):
                cells.append(Cell(seed, d, ta))
    return cells


def dependencies(defense: str) -> tuple[str, ...]:
    """The defenses whose trained models ``defense`` starts from (direct ones: its class's ``requires``)."""

    return tuple(DEFENSES.get(defense).requires)


def closure(defense: str) -> list[str]:
    out: list[str] = []
    for d in dependencies(defense):
        for x in closure(d) + [d]:
            if x not in out:
                out.append(x)
    return out


def level(defense: str) -> int:
    deps = dependencies(defense)
    return 0 if not deps else 1 + max(level(d) for d in deps)
