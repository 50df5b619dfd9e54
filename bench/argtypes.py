"""argparse types for numeric options: a NaN or an out-of-range number is refused at the command
line, naming the option, instead of silently changing what a run measures (``--tau nan`` made every
attack fail, ``--margin -1`` forced the audit's flag)."""

from __future__ import annotations

import argparse
import math
from typing import Callable


def finite_number(minimum: float, *, strict: bool, unit: str = "m") -> Callable[[str], float]:
    """A type that accepts finite numbers above ``minimum`` (``strict``) or at least ``minimum``."""
    bound = f"> {minimum:g}" if strict else f">= {minimum:g}"

    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
        if not math.isfinite(value) or (value <= minimum if strict else value < minimum):
            raise argparse.ArgumentTypeError(f"{text!r}: needs a finite number {bound} {unit}".rstrip())
        return value

    parse.__name__ = "number"  # argparse names the type in its message
    return parse


positive_metres = finite_number(0.0, strict=True)
non_negative_metres = finite_number(0.0, strict=False)


def fraction(text: str) -> float:
    """A share in [0, 1] (``--label-fraction``)."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not (0.0 <= value <= 1.0):  # NaN fails too
        raise argparse.ArgumentTypeError(f"{text!r}: needs a share between 0 and 1")
    return value


def integer_in(minimum: int, maximum: int) -> Callable[[str], int]:
    """A type that accepts whole numbers from ``minimum`` to ``maximum`` (a seed must fit numpy's
    and torch's generators; a resample count must fit in memory)."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not a whole number") from None
        if not minimum <= value <= maximum:
            raise argparse.ArgumentTypeError(f"{text!r}: needs a whole number from {minimum} to {maximum}")
        return value

    parse.__name__ = "integer"
    return parse


seed_number = integer_in(0, 2**31 - 1)
thread_count = integer_in(1, 1024)
resample_count = integer_in(0, 100_000)
