"""``bench verify``: re-run a leaderboard entry from its card and check every number.

    bench verify results/quick/leaderboard/synthetic/quick/ssat.json
    bench verify results/quick/leaderboard/synthetic/quick/*.json  # every card (one export rebuild)
    bench verify --defense ssat --cards results/quick          # the same card, found by name
    bench verify CARD --full                                   # every attacked scenario, not a sample
    bench verify CARD --record                                 # on a pass, write <card>.verified.json
    bench verify CARD --retrain --seeds 0                      # train seed 0 again; judged by the seed spread

What it checks, and the tolerance of each number: :mod:`trajrobust.verify`. Exits 1 on any
mismatch: a number, a weights hash, a plugin version or a dataset version.
"""

from __future__ import annotations

import argparse
import platform
import re
import time
from pathlib import Path
from typing import Any

from trajrobust.checks import TOLERANCES, Check
from trajrobust.cli.args import add_common_options, integer_in


def find_cards(args: argparse.Namespace) -> list[Path]:
    from trajrobust.report.site import VERIFIED_SUFFIX, card_paths

    if args.card:
        if args.defense or args.cards:
            raise ValueError("give cards, or --defense NAME --cards DIR, not both")
        # a shell glob over a card folder also matches bench verify's own records beside the cards
        cards = [c for c in args.card if not c.name.endswith(VERIFIED_SUFFIX)]
        for c in cards:
            if c.is_dir():
                raise ValueError(f"{c}: a folder; give card files, or --defense NAME --cards {c}")
            if not c.exists() and not c.is_symlink():
                raise ValueError(f"{c}: no such card")
        return cards
    if not (args.defense and args.cards):
        raise ValueError("give card files, or --defense NAME and --cards DIR")
    found = [p for p in card_paths(args.cards) if p.stem == args.defense]
    if not found:
        raise ValueError(f"--cards {args.cards}: no card of defense {args.defense!r} (the cards lie at "
                         "leaderboard/<dataset>/<preset>/<defense>.json)")
    return found


def cmd_verify(args: argparse.Namespace) -> int:
    import secrets

    from tqdm import tqdm

    from trajrobust import verify as V
    from trajrobust.report.cards import read_card

    failed: list[str] = []
    if args.record and args.retrain:
        raise ValueError("--record with --retrain: a retrain judges a few numbers against the seed spread and "
                         "re-evaluates no records; a record is written by the full check (without --retrain)")
    cards = find_cards(args)
    # the sample's key: unknown to whoever made the card, unless given (then the same scenarios again)
    draw = args.draw if args.draw is not None else secrets.randbelow(10**9)
    if not args.retrain:
        print(f"sample of {'every' if args.full else args.sample} attacked scenario(s) per model and attack, "
              f"--draw {draw}")
    for path in cards:
        t0 = time.time()
        entry = read_card(path)
        layout = V.Layout.of(path, args.export, args.weights)
        checks = V.check_declared(entry)
        if all(c.ok for c in checks):
            checks += V.check_card_numbers(entry, layout.export)
            checks += V.check_runs_against_records(entry, layout.export)
            checks += V.check_audit(entry, layout.export)
            checks += V.check_certified(entry, layout.export)
            say = (lambda msg: None) if args.quiet else (lambda msg, stem=path.stem: tqdm.write(f"{stem}: {msg}"))
            if args.retrain:
                checks += V.retrain(entry, seeds=args.seeds, cache_dir=args.cache_dir, device=args.device,
                                    progress=not args.quiet, say=say)
            else:
                again = dict(seeds=args.seeds, sample=None if args.full else args.sample, cache_dir=args.cache_dir,
                             device=args.device, progress=not args.quiet, draw=draw, say=say, root=args.root)
                checks += V.reevaluate(entry, layout, **again)
                checks += V.reevaluate_audit(entry, layout, **again)
                checks += V.reevaluate_certified(entry, layout, **again)
        ok = all(c.ok for c in checks)
        print(render(path, checks, time.time() - t0, all_rows=args.all_rows))
        if ok and args.record and args.seeds and sorted(args.seeds) != sorted(int(s) for s in entry["seeds"]):
            print(f"no record written: --seeds {','.join(map(str, args.seeds))} checks part of the card (a record "
                  "covers every seed)")
        elif ok and args.record:
            print(f"wrote {record(path, layout, checks, args, draw)}")
        failed.extend([] if ok else [str(path)])
    if len(cards) > 1:
        print(f"\n{len(cards)} cards: {len(cards) - len(failed)} passed, {len(failed)} failed"
              + "".join(f"\n  FAIL {f}" for f in failed))
    return 1 if failed else 0


def condensed(checks: list[Any]) -> list[Any]:
    """Every failed check, and the passed ones of each model (``seed S, ATTACK: ...``) as one row:
    how many passed and the largest difference among them (``--all-rows`` shows each)."""
    out, groups = [], {}
    for c in checks:
        # a re-evaluated model's rows ("seed 0, ade: ..."; its audit's: "seed 0, ade: audit: ...", its
        # certified bounds': "seed 0, ade: certified: ..."), not a retrain's ("seed 0 retrained: ...")
        found = re.match(r"(seed \d+, [^:]+)(: audit|: certified)?:", c.number)
        model = "".join(g or "" for g in found.groups()) if found else None
        if c.ok and model is not None and c.tolerance == "scenario":
            groups.setdefault(model, []).append(c)
            if len(groups[model]) == 1:
                out.append(model)  # its place in the order
        else:
            out.append(c)
    rows = []
    for item in out:
        if isinstance(item, str):
            mine = groups[item]
            worst = max((c.worst if c.worst is not None else c.difference or 0.0) for c in mine)
            what = "every member and objective, and the worst case" if item.endswith(": audit") else \
                "every radius's bounds, flags and benign ADEs" if item.endswith(": certified") else \
                "benign, every attack and setting"
            rows.append(Check(f"{item}: {len(mine)} re-evaluated numbers ({what})",
                              "-", "-", "scenario", True, worst=worst))
        else:
            rows.append(item)
    return rows


def render(path: Path, checks: list[Any], seconds: float, all_rows: bool = True) -> str:
    from tabulate import tabulate

    shown = checks if all_rows else condensed(checks)
    rows = [[c.number, _fmt(c.card), _fmt(c.rerun), _fmt(c.difference if c.worst is None else c.worst),
             "exact" if c.tolerance == "exact" else
             f"{c.allowed:.3g} ({c.tolerance})" if c.allowed is not None else
             f"{TOLERANCES[c.tolerance][0]:g} ({c.tolerance})",
             "pass" if c.ok else "FAIL"] for c in shown]
    bad = sum(not c.ok for c in checks)
    head = f"\n{path}: {'PASS' if not bad else f'FAIL ({bad} of {len(checks)} checks)'} in {seconds:.0f} s"
    notes = "\n".join(f"  tolerance {k} = {v:g}: {why}" for k, (v, why) in TOLERANCES.items())
    return (head + "\n" + tabulate(rows, headers=["number", "card", "re-run", "difference", "tolerance", "result"])
            + "\n" + notes)


def _fmt(x: Any) -> str:
    if isinstance(x, float):
        return f"{x:.6g}"
    text = str(x)
    return text if len(text) <= 40 else text[:37] + "..."


def record(path: Path, layout: Any, checks: list[Any], args: argparse.Namespace, draw: int) -> Path:
    """``<card>.verified.json``: who verified the card, with what and when, and the SHA-256 of the
    card and of its export's manifest (the site shows it only while the card is that card)."""
    import hashlib

    from trajrobust.io import atomic_write_json
    from trajrobust.store.provenance import git_info, versions

    diffs = [c.worst if c.worst is not None else c.difference for c in checks]
    doc = {"card": path.name, "card_sha256": hashlib.sha256(path.read_bytes()).hexdigest(),
           "export_manifest_sha256": hashlib.sha256((layout.export / "manifest.json").read_bytes()).hexdigest(),
           "draw": draw, "verified_at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
           "verifier": {"trajrobust_commit": git_info().get("git_commit"), "uncommitted_changes": git_info().get("git_dirty") == "true",
                        "versions": versions(),
                        "machine": f"{platform.machine()} {platform.processor() or platform.platform()}",
                        "device": args.device},
           "seeds": sorted({int(c.number.split(",")[0].split()[1]) for c in checks if c.number.startswith("seed ")}),
           "scenarios_per_attack": "retrained" if args.retrain else "all" if args.full else args.sample,
           "checks": len(checks), "largest_difference": max((d for d in diffs if d is not None), default=0.0)}
    out = path.with_suffix(".verified.json")
    atomic_write_json(out, doc)
    return out


def add_parser(sub: argparse._SubParsersAction) -> None:
    from trajrobust.matrix.grid import parse_seeds
    from trajrobust.verify import SAMPLE

    p = sub.add_parser("verify", help="re-run a leaderboard entry from its card and check every number",
                       description=__doc__.split("\n\n")[0])
    p.add_argument("card", nargs="*", type=Path, help="cards (leaderboard/<dataset>/<preset>/<defense>.json)")
    p.add_argument("--defense", default=None, help="find the card of this defense under --cards")
    p.add_argument("--cards", type=Path, default=None, help="a results folder (or any folder holding cards)")
    p.add_argument("--export", type=Path, default=None, help="the run export (default: the results folder's runs/)")
    p.add_argument("--weights", type=Path, default=None, help="the shipped weights (default: the results folder's weights/)")
    p.add_argument("--seeds", type=parse_seeds, default=None, help="seeds to re-evaluate (default: every shipped one)")
    p.add_argument("--sample", type=integer_in(1, 10**6), default=SAMPLE,
                   help="attacked scenarios per model and attack, drawn by keyed hash (default %(default)s)")
    p.add_argument("--draw", type=integer_in(0, 10**18), default=None,
                   help="the sample's key (default: a random one, printed; give it to re-check the same scenarios)")
    p.add_argument("--full", action="store_true", help="every attacked scenario")
    p.add_argument("--retrain", action="store_true",
                   help="train the cells of --seeds (default the card's first seed) again from scratch and judge "
                        "each number against the entry's seed spread (minutes per model at quick)")
    p.add_argument("--record", action="store_true", help="on a pass, write <card>.verified.json beside the card")
    p.add_argument("--root", type=Path, default=None,
                   help="a real dataset's folder (its cards' splits are re-created from it, or from --cache-dir)")
    p.add_argument("--all-rows", action="store_true",
                   help="print every re-evaluated number's row (default: each model's passes as one row, every "
                        "failure in full)")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    add_common_options(p)
    p.set_defaults(func=cmd_verify)
