"""Which leaderboard cards a pull request's changes put in question (``scripts/ci_verify.sh``).

    python -m trajrobust.cichanges origin/main    # NUL-separated card paths on stdout

Git's names are read NUL-separated (``git diff -z``: a name with spaces, quotes or non-ASCII
letters is itself, never quoted) and without rename detection (``--no-renames``: a card moved is a
deletion and an addition, each seen). Then:

- **any** change under ``results/<folder>/`` (a card, a picture, weights, the run export, a
  verification record, a deletion) verifies every card of that folder: its numbers come from its
  export and weights together;
- a path under ``results/`` that is not inside a results folder (one with ``meta.json``, which CI
  rebuilds) is an error: CI could neither rebuild nor verify it, so it cannot be published;
- a change to code that computes numbers (``bench/``, ``defenses/``, ``attacks/``, ``datasets/``,
  ``tests/plugins/``, ``pyproject.toml``) verifies every committed card.

Deleted cards are listed on stderr: nothing is left to verify, and a reviewer must see them.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

#: code whose change may move any number
NUMBER_CODE = ("bench/", "defenses/", "attacks/", "datasets/", "tests/plugins/", "pyproject.toml")
VERIFIED_SUFFIX = ".verified.json"  # trajrobust.report.site.VERIFIED_SUFFIX (this module imports nothing heavy)


class NotAResultsFolder(ValueError):
    """A change under ``results/`` outside any folder CI rebuilds."""


def changed_paths(base: str, repo: Path = Path(".")) -> list[tuple[str, str]]:
    """(status letter, path) of every file changed between ``base`` and HEAD, renames split."""
    out = subprocess.run(["git", "diff", "-z", "--name-status", "--no-renames", f"{base}...HEAD"], cwd=repo,
                         capture_output=True, check=True).stdout.decode("utf-8", "surrogateescape")
    parts = out.split("\0")
    return [(parts[i][:1], parts[i + 1]) for i in range(0, len(parts) - 1, 2) if parts[i]]


def folder_cards(folder: Path) -> list[Path]:
    """Every card of a results folder (``leaderboard/<dataset>/<preset>/<defense>.json``)."""
    return sorted(p for p in folder.glob("leaderboard/*/*/*.json") if not p.name.endswith(VERIFIED_SUFFIX))


def results_folder(path: str, repo: Path) -> Path:
    """``results/<folder>`` of a changed path, which must be a results folder (its ``meta.json``)."""
    parts = Path(path).parts
    if len(parts) < 3:
        raise NotAResultsFolder(f"{path}: a file directly under results/, outside any results folder; CI neither "
                                "rebuilds nor verifies it")
    folder = Path(*parts[:2])
    if not (repo / folder / "meta.json").is_file():
        raise NotAResultsFolder(f"{path}: {folder} is not a results folder (no meta.json, so CI cannot rebuild "
                                f"it from its export): write it with bench tables --export-runs")
    return folder


def cards_to_verify(changes: list[tuple[str, str]], repo: Path = Path(".")) -> tuple[list[Path], list[str]]:
    """(cards, deleted cards) that ``changes`` put in question."""
    folders: set[Path] = set()
    deleted = []
    every = False
    for status, path in changes:
        if path.startswith("results/"):
            gone = status == "D" and len(Path(path).parts) > 2 and not (repo / Path(*Path(path).parts[:2])).exists()
            if not gone:  # a folder deleted whole leaves nothing to verify: its cards are listed below
                folders.add(repo / results_folder(path, repo))
            if status == "D" and "/leaderboard/" in path and path.endswith(".json") and not path.endswith(VERIFIED_SUFFIX):
                deleted.append(path)
        elif path.startswith(NUMBER_CODE):
            every = True
    if every:
        folders |= {p.parent for p in (repo / "results").glob("*/meta.json")}
    cards = sorted({c.relative_to(repo) for f in folders for c in folder_cards(f)})
    return cards, deleted


def main(argv: list[str] | None = None) -> int:
    args = sys.argv[1:] if argv is None else argv
    if len(args) != 1:
        print("usage: python -m trajrobust.cichanges BASE_REF", file=sys.stderr)
        return 2
    try:
        cards, deleted = cards_to_verify(changed_paths(args[0]))
    except subprocess.CalledProcessError as exc:
        print(f"git diff {args[0]}...HEAD failed: {exc.stderr.decode(errors='replace').strip()}", file=sys.stderr)
        return 2
    except NotAResultsFolder as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    for d in deleted:
        print(f"deleted card (nothing to verify; a reviewer must agree): {d}", file=sys.stderr)
    sys.stdout.buffer.write(b"".join(str(c).encode("utf-8", "surrogateescape") + b"\0" for c in cards))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
