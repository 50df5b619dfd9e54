"""``bench leaderboard --add``: a plugin's entries join the committed cards of a leaderboard folder,
compared with them field by field, re-ranked by the leaderboard's rule and written as a whole."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from trajrobust.io import atomic_write_bytes, atomic_write_json, staged_output
from trajrobust.report.cards import (
    VERIFIED_SUFFIX,
    entry_dir,
    entry_model,
    incomparable,
    read_card,
    safe_name,
    validate_entry,
)
from trajrobust.report.leaderboard import rank_group
from trajrobust.store import FileLock


def add_entries(new: list[dict[str, Any]], cards_dir: str | Path, figures: dict[str, bytes] | None = None,
                replace: bool = False) -> list[Path]:
    """Put ``new`` entries (from :func:`build_entries` on the adder's own store) into the leaderboard
    folder ``cards_dir`` (``leaderboard/<dataset>/<preset>/`` below it, created if missing) beside
    the cards already there, then re-rank every card of each touched (dataset, preset) by
    :func:`rank_group`'s rule and rewrite them. ``figures``: defense -> PNG bytes to write beside
    its card. Refuses an entry whose threat model (:data:`COMPARABLE`) or seeds differ from the
    cards it would be ranked with: those numbers do not measure the same thing."""
    out = Path(cards_dir)
    board = out / "leaderboard"
    # the whole leaderboard/ folder is rewritten in a staging copy and swapped in at the end: a kill
    # part-way never leaves two rank-1 cards or a card without its picture

    lock = FileLock(out / ".leaderboard.lock")  # two --add at once: the second waits, then sees the first's
    lock.acquire()
    try:
        with staged_output(board, keep=lambda rel: True) as stage:
            written = _add_into(new, out, stage, figures, replace)
    finally:
        lock.release()
    return [board / p.relative_to(stage) for p in written]


def _add_into(new: list[dict[str, Any]], out: Path, stage: Path, figures: dict[str, bytes] | None,
              replace: bool) -> list[Path]:
    written: list[Path] = []
    for (ds, preset, model) in sorted({(e["dataset"], e["preset"], entry_model(e)) for e in new}):
        shown = entry_dir(out, ds, preset, model)  # the path errors name; the files go to its staged copy
        folder = stage / shown.relative_to(out / "leaderboard")
        # bench verify's records (<card>.verified.json) lie beside the cards: they are not cards
        existing = {p.stem: read_card(p) for p in sorted(shown.glob("*.json"))
                    if not p.name.endswith(VERIFIED_SUFFIX)} if shown.is_dir() else {}
        mine = {e["defense"]: e for e in new if (e["dataset"], e["preset"], entry_model(e)) == (ds, preset, model)}
        taken = sorted(d for d in mine if safe_name(d, "defense") in existing)
        if taken and not replace:
            raise ValueError(f"{shown}: a card of {', '.join(taken)} is already there; --replace replaces it "
                             f"(for 'original' that changes the reference every mitigation is measured from)")
        for d, e in mine.items():
            for other, card in existing.items():
                if other in mine:
                    continue
                differ = incomparable(e, card)
                if differ:
                    what = ", ".join(differ)
                    raise ValueError(f"{shown / (d + '.json')}: not comparable with {other}.json ({what} differ); "
                                     f"run the matrix for {d} with the same preset, seeds and evaluation budget")
        group = list({**existing, **mine}.values())
        for e in group:
            validate_entry(e)
        for e in rank_group(group):
            path = folder / f"{safe_name(e['defense'], 'defense')}.json"
            atomic_write_json(path, e)
            written.append(path)
        for d in mine:
            path = folder / f"{safe_name(d, 'defense')}.png"
            if figures and d in figures:
                atomic_write_bytes(path, figures[d])
                written.append(path)
            elif path.exists():  # a replaced entry without a picture must not keep its predecessor's
                path.unlink()
    return written
