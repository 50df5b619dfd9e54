"""Reading committed results files for the doc figures (trajrobust.report.docfigures and
docfigures_docs): every reader raises ``FigureError`` naming the file or row it cannot find."""

from __future__ import annotations

import csv
import json
from pathlib import Path


class FigureError(ValueError):
    """A block cannot be rendered: a results file or one of its rows is missing (the message names it)."""


# --- reading results files ---------------------------------------------------------------------

def _json(path: Path) -> dict:
    if not path.is_file():
        raise FigureError(f"{path}: missing (a doc figure is rendered from it)")
    return json.loads(path.read_text())


def _csv(path: Path) -> list[dict[str, str]]:
    if not path.is_file():
        raise FigureError(f"{path}: missing (a doc figure is rendered from it)")
    with path.open(newline="") as f:
        return list(csv.DictReader(f))


def _row(rows: list[dict[str, str]], path: Path, **match: str) -> dict[str, str]:
    hits = [r for r in rows if all(r.get(k) == v for k, v in match.items())]
    if len(hits) != 1:
        what = ", ".join(f"{k}={v}" for k, v in match.items())
        raise FigureError(f"{path}: {'no' if not hits else len(hits)} rows with {what} (one expected)")
    return hits[0]


def _cards(root: Path, folder: str) -> tuple[Path, list[dict]]:
    """Every leaderboard card of a results folder, ranked (one dataset and preset per folder)."""
    base = root / "results" / folder / "leaderboard"
    paths = sorted(p for p in base.glob("*/*/*.json") if not p.name.endswith(".verified.json"))
    if not paths:
        raise FigureError(f"{base}: no leaderboard cards (<dataset>/<preset>/<defense>.json)")
    cards = [_json(p) for p in paths]
    for p, c in zip(paths, cards):
        if not isinstance(c.get("rank"), int):
            raise FigureError(f"{p}: no rank")
    return paths[0].parent, sorted(cards, key=lambda c: c["rank"])


def _mean(card: dict, field: str, where: Path) -> float:
    try:
        return float(card[field]["mean"])
    except (KeyError, TypeError):
        raise FigureError(f"{where}/{card.get('defense', '?')}.json: no {field}.mean") from None


def _pct(card: dict, field: str, where: Path) -> str:
    if card.get("defense") == "original":
        return "(reference)"
    value = _mean(card, field, where)
    ci = card[field].get("ci95")
    return f"{value:.1f} [{ci[0]:.1f}, {ci[1]:.1f}]" if ci else f"{value:.1f}"


def _signed(x: float) -> str:
    return f"{x + 0.0:+.2f}".replace("-0.00", "+0.00")  # no negative zero in a table


def _rel(root: Path, path: Path) -> str:
    return str(path.relative_to(root))
