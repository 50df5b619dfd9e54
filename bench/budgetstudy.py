"""The budget study's grid and selection rule (docs/BUDGETS.md; run by scripts/budget_study.py).

Every defense that fine-tunes the trained Original gets the same treatment: a fixed grid of
candidate budgets (``grid``), each trained on the training split for every seed and measured on the
**validation** split only, and one rule (``choose``) written down before any number was seen:

- benign cost = mean benign validation ADE over the seeds / Original's on the same seeds;
- robust error = mean ADE under the ADE attack (default setting) on a seeded validation subset;
- admissible: benign cost at most ``MAX_BENIGN_COST`` (1.15x);
- chosen: the admissible candidate with the lowest robust error; one within ``TIE_SHARE`` (1 %) of
  the lowest that comes earlier in the grid (the grid is ordered cheapest first) is taken instead;
- no admissible candidate: the one with the lowest benign cost, flagged ``admissible = False``;
- second phase: the train-attack budgets tried on Standard AT that beat the same rate at the
  preset's attack by more than ``TIE_SHARE`` are tried on the SSAT family too
  (``attack_budgets_that_matter``);
- the training guard: a defense's chosen candidate is trained under the matrix's other train
  attacks (``GUARD_TRAIN_ATTACKS``) for every seed, and one whose model there ends worse than
  constant velocity on validation (the guard every training stage runs, ``trajrobust.train``) is
  inadmissible: the rule chooses again without it (``guard_failures``). A budget the matrix cannot
  train is not a budget; the study itself measures under the ADE attack only.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Iterable, Mapping

import numpy as np

from trajrobust.budgets import Budget

#: the rule's bound on the benign cost (benign validation ADE / Original's)
MAX_BENIGN_COST = 1.15
#: robust errors within this share of the lowest count as equal; the cheaper candidate wins
TIE_SHARE = 0.01
#: the defenses the study covers: each fine-tunes the trained Original (SSAT's family from its AAE stage)
ADVERSARIAL = ("standard-at", "ssat", "mixup-ssat", "unsup-ssat")
AUGMENTATION = ("heuristic-aug", "data-aug")
#: the train attack the adversarial candidates train under (the leaderboard's; the budget is then
#: used for every train attack)
STUDY_TRAIN_ATTACK = "ade"
#: the matrix's other train attacks, under which a chosen budget must still train (the guard);
#: longitudinal first, the one that has diverged
GUARD_TRAIN_ATTACKS = ("longitudinal", "lateral")


@dataclass(frozen=True)
class Candidate:
    """A named budget of the grid: ``rate`` multiplies the preset's ``train.finetune_lr_scale``."""

    name: str
    rate: float = 1.0
    adv_epochs: int | None = None
    iterations: int | None = None
    restarts: int | None = None
    benign_weight: float | None = None

    def budget(self, base_scale: float) -> Budget:
        sets = []
        if self.rate != 1.0:
            sets.append(f"train.finetune_lr_scale={base_scale * self.rate:g}")
        if self.adv_epochs is not None:
            sets.append(f"train.adv_epochs={self.adv_epochs}")
        if self.iterations is not None:
            sets.append(f"train_attack.iterations={self.iterations}")
        if self.restarts is not None:
            sets.append(f"train_attack.restarts={self.restarts}")
        return Budget(tuple(sets), {} if self.benign_weight is None else {"benign_weight": self.benign_weight})


#: every adversarial defense's grid, cheapest first: the rate (the strongest lever in issue 39's
#: controlled run), a second epoch, and a benign term (``benign_weight``, a benign share of the loss)
ADVERSARIAL_GRID = (
    Candidate("preset"), Candidate("rate x4", rate=4), Candidate("rate x16", rate=16),
    Candidate("rate x16, benign 1", rate=16, benign_weight=1.0),
    Candidate("rate x64, benign 1", rate=64, benign_weight=1.0),
    Candidate("rate x16, 2 epochs", rate=16, adv_epochs=2),
)
#: Standard AT also tries the train-time attack's own budget; where neither beats the rate x16
#: candidate by more than TIE_SHARE, the other adversarial defenses keep the preset's attack budget
ATTACK_BUDGET_GRID = (
    Candidate("rate x16, 10 iterations", rate=16, iterations=10),
    Candidate("rate x16, 2 restarts", rate=16, restarts=2),
)
#: the augmentations fine-tune without an attack: their rate is their budget
AUGMENTATION_GRID = (Candidate("preset"), Candidate("rate x4", rate=4), Candidate("rate x16", rate=16))


#: every candidate, cheapest first (2 restarts cost about 1.75x one epoch's training, 2 epochs 2x,
#: 10 iterations about 2.75x); a grid is the subset a defense tries, in this order
COST_ORDER = ADVERSARIAL_GRID[:-1] + ATTACK_BUDGET_GRID[1:] + ADVERSARIAL_GRID[-1:] + ATTACK_BUDGET_GRID[:1]


def grid(defense: str, extra: tuple[Candidate, ...] = ()) -> tuple[Candidate, ...]:
    """The candidates of ``defense``, cheapest first; ``extra``: the train-attack budgets that
    Standard AT found to matter (``attack_budgets_that_matter``), which the SSAT family then tries."""
    if defense == "standard-at":
        allowed = ADVERSARIAL_GRID + ATTACK_BUDGET_GRID
    elif defense in ADVERSARIAL:
        allowed = ADVERSARIAL_GRID + tuple(extra)
    elif defense in AUGMENTATION:
        return AUGMENTATION_GRID
    else:
        raise ValueError(f"the budget study covers {', '.join(ADVERSARIAL + AUGMENTATION)}, not {defense!r}")
    return tuple(c for c in COST_ORDER if c in allowed)


def _safe(candidate: str) -> str:
    return candidate.replace(" ", "").replace(",", "_")


def row_name(defense: str, candidate: str, seed: int) -> str:
    """The file of one measurement in ``rows/``."""
    return f"{defense}__{_safe(candidate)}__s{seed}.json"


def guard_name(defense: str, candidate: str, attack: str, seed: int) -> str:
    """The file of one training-guard result in ``guard/``."""
    return f"{defense}__{_safe(candidate)}__{attack}__s{seed}.json"


#: the fields every record needs, and their types: ``rows/`` (a measurement), ``guard/`` (a guard result)
RECORD_FIELDS = {
    "rows": {"defense": str, "candidate": str, "seed": int, "val_ade": float, "val_robust": float, "budget": dict},
    "guard": {"defense": str, "candidate": str, "seed": int, "train_attack": str, "passed": bool, "budget": dict},
}


def _typed(value: Any, kind: type) -> bool:
    if kind is float:
        return isinstance(value, (int, float)) and not isinstance(value, bool) and bool(np.isfinite(value))
    if kind is int:
        return isinstance(value, int) and not isinstance(value, bool)
    return isinstance(value, kind)


def check_record(name: str, rec: Any, folder: str, scale: float | None = None, **expect: Any) -> str | None:
    """What is wrong with one record of ``folder`` (rows | guard) stored in file ``name``, or None.
    ``scale``: the preset's ``train.finetune_lr_scale`` (the candidate's budget must be the one it
    gives); ``expect``: dataset / preset / val_subset the record must have where it states them
    (rows written before they were recorded state none)."""
    if not isinstance(rec, dict):
        return "not a JSON object"
    for field_name, kind in RECORD_FIELDS[folder].items():
        if field_name not in rec:
            return f"no field {field_name!r}"
        if not _typed(rec[field_name], kind):
            return f"field {field_name!r} is {rec[field_name]!r}, not {kind.__name__}"
    for key, want in expect.items():
        if want is not None and key in rec and rec[key] != want:
            return f"made with {key} {rec[key]!r}, not this study's {want!r} (another study's record?)"
    d, c, s = rec["defense"], rec["candidate"], rec["seed"]
    if folder == "guard" and rec["train_attack"] not in GUARD_TRAIN_ATTACKS:
        return f"train_attack {rec['train_attack']!r} is not one the guard trains under ({', '.join(GUARD_TRAIN_ATTACKS)})"
    want_name = guard_name(d, c, rec["train_attack"], s) if folder == "guard" else row_name(d, c, s)
    if want_name != name:
        return f"holds {d} / {c!r} / seed {s}, whose file is {want_name}"
    if d == "original" and folder == "rows":
        cand = Candidate("-") if c == "-" else None
    else:
        try:
            cand = next((x for x in grid(d, ATTACK_BUDGET_GRID) if x.name == c), None)
        except ValueError as exc:
            return str(exc)
    if cand is None:
        return f"{d} has no candidate {c!r} in the grid"
    want = cand.budget(scale).to_json() if scale is not None or d == "original" else None
    if want is not None and rec["budget"] != want:
        return f"budget {rec['budget']} is not candidate {c!r}'s at this preset ({want})"
    return None


def attack_budgets_that_matter(summary: list[dict[str, Any]]) -> tuple[Candidate, ...]:
    """The train-attack budgets (``ATTACK_BUDGET_GRID``) whose Standard AT robust error is more than
    ``TIE_SHARE`` below "rate x16"'s (the same rate with the preset's attack): the rule's second
    phase studies the SSAT family at them too. Empty until Standard AT is measured on every seed."""
    mine = {r["candidate"]: r for r in summary if r["defense"] == "standard-at"}
    base = mine.get("rate x16")
    if base is None or any(c.name not in mine for c in ATTACK_BUDGET_GRID):
        return ()
    return tuple(c for c in ATTACK_BUDGET_GRID if mine[c.name]["val_robust"] < base["val_robust"] * (1 - TIE_SHARE))


def summarise(rows: Iterable[Mapping[str, Any]], seeds: list[int]) -> list[dict[str, Any]]:
    """One row per (defense, candidate) measured on every seed: means, spreads and the benign cost
    against Original's mean over the same seeds. Candidates missing a seed are left out (named by
    ``missing``)."""
    rows = list(rows)
    orig = {r["seed"]: r for r in rows if r["defense"] == "original"}
    if any(s not in orig for s in seeds):
        raise ValueError(f"Original is not measured on every seed ({sorted(orig)} of {seeds}): run the study first")
    orig_ade = float(np.mean([orig[s]["val_ade"] for s in seeds]))
    orig_robust = float(np.mean([orig[s]["val_robust"] for s in seeds]))
    out = [{"defense": "original", "candidate": "-", "val_ade": orig_ade, "benign_cost": 1.0,
            "val_robust": orig_robust, "val_ade_seeds": [orig[s]["val_ade"] for s in seeds],
            "val_robust_seeds": [orig[s]["val_robust"] for s in seeds], "budget": Budget().to_json()}]
    order: dict[tuple[str, str], list[Mapping[str, Any]]] = {}
    for r in rows:
        if r["defense"] != "original":
            order.setdefault((r["defense"], r["candidate"]), []).append(r)
    for (defense, name), group in order.items():
        by_seed = {r["seed"]: r for r in group}
        if any(s not in by_seed for s in seeds):
            continue
        ade = [by_seed[s]["val_ade"] for s in seeds]
        robust = [by_seed[s]["val_robust"] for s in seeds]
        out.append({"defense": defense, "candidate": name, "val_ade": float(np.mean(ade)),
                    "benign_cost": float(np.mean(ade)) / orig_ade, "val_robust": float(np.mean(robust)),
                    "val_ade_seeds": ade, "val_robust_seeds": robust, "budget": by_seed[seeds[0]]["budget"],
                    "train_seconds": float(np.mean([by_seed[s].get("train_seconds", np.nan) for s in seeds]))})
    return out


def guard_failures(guard_rows: Iterable[Mapping[str, Any]], defense: str) -> dict[str, str]:
    """``defense``'s candidates that failed the training guard: name -> where (train attack, seed)."""
    out: dict[str, str] = {}
    for r in sorted(guard_rows, key=lambda r: (r["candidate"], r["train_attack"], r["seed"])):
        if r["defense"] == defense and not r["passed"] and r["candidate"] not in out:
            out[r["candidate"]] = f"{r['train_attack']}, seed {r['seed']}"
    return out


def choose(summary: list[dict[str, Any]], defense: str, extra: tuple[Candidate, ...] = (),
           failed: Iterable[str] = ()) -> dict[str, Any] | None:
    """The rule (module docstring) on ``defense``'s summarised candidates of its grid, in grid order;
    ``failed``: the candidates that failed the training guard (inadmissible)."""
    names = [c.name for c in grid(defense, extra)]
    failed = set(failed)
    cands = sorted((r for r in summary if r["defense"] == defense and r["candidate"] in names),
                   key=lambda r: names.index(r["candidate"]))
    if not cands:
        return None
    admissible = [r for r in cands if r["benign_cost"] <= MAX_BENIGN_COST and r["candidate"] not in failed]
    if not admissible:  # flagged, with why: the table and chosen.json both say so
        pool = [r for r in cands if r["candidate"] not in failed]
        flag = "no candidate within the bound (the lowest benign cost is taken)" if pool else \
            "every candidate failed the training guard: no budget the matrix can train"
        return {**min(pool or cands, key=lambda r: r["benign_cost"]), "admissible": False, "flag": flag}
    best = min(r["val_robust"] for r in admissible)
    first = next(r for r in admissible if r["val_robust"] <= best * (1 + TIE_SHARE))
    return {**first, "admissible": True}
