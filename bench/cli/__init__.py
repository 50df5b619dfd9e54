"""The ``bench`` command line.

    bench run --defense ssat --train-attack ade --test-attack all      # train (or load) and evaluate
    bench list [datasets|attacks|defenses|models]                      # what is registered, and from where
    bench data inspect|export ...                                      # real dataset adapters
    bench perf attack|strength|data ...                                # speed and strength benchmarks
    bench matrix / bench tables / bench leaderboard                    # the generalization matrix and tables
    bench audit --defense original                                     # attack ensemble, worst case, masking checks
    bench certify --defense original                                   # certified bounds by median smoothing

Options every command shares: ``--device``, ``--cache-dir`` (env ``TRAJROBUST_CACHE``),
``--tracking-uri`` (env ``MLFLOW_TRACKING_URI``) (:mod:`trajrobust.cli.args`). One module per
subcommand family; they import the pipeline, never this package.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from trajrobust.cli import audit, certify, data, listing, perf, results, run, transfer, verify


def build_parser() -> argparse.ArgumentParser:
    """``bench`` with every subcommand; each module of this package registers its own."""
    parser = argparse.ArgumentParser(prog="bench", description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="command", required=True)
    run.add_parser(sub)
    listing.add_parser(sub)
    perf_sub = sub.add_parser("perf", help="speed benchmarks").add_subparsers(dest="perf_command", required=True)
    perf.add_perf_parsers(perf_sub)
    audit.add_parser(sub)
    certify.add_parser(sub)
    transfer.add_parser(sub)
    verify.add_parser(sub)
    data.add_data_parser(sub)
    data.add_perf_data_parser(perf_sub)
    results.add_parsers(sub)
    return parser


def error_line(exc: BaseException) -> str:
    """One line for a user error. A bare ``KeyError('seed')`` from a lookup in a file's record would
    print as ``'seed'``: say it is a missing field, and where the code looked for it."""
    if isinstance(exc, KeyError) and len(exc.args) == 1 and not str(exc.args[0]).count(" "):
        import traceback

        frames = [f for f in traceback.extract_tb(exc.__traceback__) if "trajrobust" in f.filename
                  or "/bench/" in f.filename or "/attacks/" in f.filename or "/defenses/" in f.filename
                  or "/datasets/" in f.filename]
        where = f" (looked up in {Path(frames[-1].filename).name}:{frames[-1].lineno}, {frames[-1].name})" if frames else ""
        return f"a record has no field {exc.args[0]!r}{where}: the input this command read lacks it"
    if isinstance(exc, ValueError) and "could not be broadcast" in str(exc):
        return f"arrays of mismatched shapes: {exc} (an input file's arrays do not match its scenarios)"
    return str(exc)


def interrupted_note(args: argparse.Namespace) -> str:
    """What an interrupted command left: a training's finished epochs are checkpointed in the
    cache, so the same command resumes after the last of them; its MLflow run is marked FAILED."""
    cache = getattr(args, "cache_dir", None)
    if cache is None:
        return ""
    tracked = (" Its MLflow run is marked FAILED; the rerun logs a new one."
               if getattr(args, "command", None) == "run" and not getattr(args, "no_track", True) else "")
    return (f" Every finished training epoch is checkpointed under {cache}/models: run the same command again "
            f"to resume after the last one.{tracked}")


def main(argv: list[str] | None = None) -> int:
    # MKL may use fewer threads when the machine is busy, which changes float reduction order and
    # so the numbers; a fixed thread count needs it off (set before torch is first imported)
    os.environ.setdefault("MKL_DYNAMIC", "FALSE")
    if not sys.stdout.isatty() and hasattr(sys.stdout, "reconfigure"):
        sys.stdout.reconfigure(line_buffering=True)  # a log shows each progress line as it happens, in order
    parser = build_parser()
    args = parser.parse_args(argv)
    quiet = getattr(args, "quiet", False) and "TQDM_DISABLE" not in os.environ
    if quiet:
        os.environ["TQDM_DISABLE"] = "1"  # every tqdm bar, dataset builders' included
    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt:  # Ctrl-C: what was kept and how to go on, not a traceback
        if os.environ.get("TRAJROBUST_TRACEBACK"):
            raise
        print(f"\nbench: interrupted.{interrupted_note(args)}", file=sys.stderr)
        return 130
    except (KeyError, ValueError, OSError, RuntimeError) as exc:
        # user errors (unknown names list the valid ones; bad files name file, row and problem)
        if os.environ.get("TRAJROBUST_TRACEBACK"):
            raise
        print(f"bench: error: {error_line(exc)}", file=sys.stderr)
        print("(set TRAJROBUST_TRACEBACK=1 for the traceback)", file=sys.stderr)
        return 2
    finally:
        if quiet:
            os.environ.pop("TQDM_DISABLE", None)
