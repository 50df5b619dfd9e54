"""Render the result figures the README and docs/ quote from the committed results folders.

    python scripts/render_doc_figures.py          # rewrite every <!-- results:begin NAME --> block
    python scripts/render_doc_figures.py --check  # exit 1 naming each stale block and its file

Run it after regenerating a results folder (the blocks and their sources: trajrobust.report.docfigures).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from trajrobust.report.docfigures import FigureError, render_all

ROOT = Path(__file__).resolve().parents[1]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--check", action="store_true", help="write nothing; exit 1 if a block is stale")
    ap.add_argument("--root", type=Path, default=ROOT, help="repository root (default: this checkout)")
    args = ap.parse_args(argv)
    try:
        stale = render_all(args.root, write=not args.check)
    except FigureError as e:
        print(f"render_doc_figures: {e}", file=sys.stderr)
        return 2
    if args.check and stale:
        print("stale result figures (run python scripts/render_doc_figures.py):", *stale, sep="\n  ", file=sys.stderr)
        return 1
    print("\n".join(f"rendered {s}" for s in stale) if stale else "every result figure is current")
    return 0


if __name__ == "__main__":
    sys.exit(main())
