"""``bench list``: what is registered (datasets, attacks, defenses, models), each with its source."""

from __future__ import annotations

import argparse

from tabulate import tabulate


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("list", help="registered datasets, attacks, defenses and models with their source")
    p.add_argument("kind", nargs="?", choices=["datasets", "attacks", "defenses", "models"])
    p.set_defaults(func=cmd_list)


def cmd_list(args: argparse.Namespace) -> int:
    from trajrobust.registry import REGISTRIES, printable

    kinds = [args.kind] if args.kind else list(REGISTRIES)
    for kind in kinds:
        reg = REGISTRIES[kind]
        rows = [[printable(e.name), printable(e.source),
                 printable((e.obj.__doc__ or "").strip().splitlines()[0]) if (e.obj.__doc__ or "").strip() else ""]
                for e in reg.entries()]
        print(f"{kind}:")
        print(tabulate(rows, headers=["name", "source", "description"]))
        for w in reg.plugin_warnings:
            print(f"warning: {printable(w)}")
        print()
    return 0
