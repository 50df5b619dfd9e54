"""Fuzzing the three adapters: random corruptions of real-format files (byte flips, cuts, inserted
bytes and lines) must end in a ``DatasetFormatError`` that names the file, or in a parse whose
scenarios are finite; never in another exception. Seeded (``derandomize``) and bounded, so CI is
fast and repeatable; ``TRAJROBUST_FUZZ_EXAMPLES`` raises the count for a longer local run.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

sys.path.insert(0, str(Path(__file__).parent))
import fixtures_real as fx  # noqa: E402

from trajrobust.datasets import apolloscape as ap  # noqa: E402
from trajrobust.datasets import argoverse1 as a1  # noqa: E402
from trajrobust.datasets import argoverse2 as a2  # noqa: E402
from trajrobust.datasets.raw import DatasetFormatError

EXAMPLES = int(os.environ.get("TRAJROBUST_FUZZ_EXAMPLES", "60"))
FUZZ = settings(max_examples=EXAMPLES, deadline=None, derandomize=True, database=None,
                suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])

# an edit: (where, as a fraction of the file, what, a byte or a text line)
EDITS = st.lists(st.tuples(st.floats(0, 1, allow_nan=False), st.sampled_from(["flip", "cut", "insert", "line", "dup"]),
                           st.integers(0, 255)), min_size=1, max_size=4)
TEXT_LINES = [b"", b"nan", b"1e309", b"-", b",,,,,", b"0 0 0 0 0 0 0 0 0 0", b"\x00\x01", b"9" * 40,
              b"315967743.5,00000000-0000-0000-0000-000000000000,AGENT,1e300,2,PIT"]


def corrupt(data: bytes, edits: list[tuple[float, str, int]]) -> bytes:
    for frac, op, b in edits:
        i = min(int(frac * len(data)), max(len(data) - 1, 0))
        if op == "flip" and data:
            data = data[:i] + bytes([data[i] ^ (1 << (b % 8))]) + data[i + 1:]
        elif op == "cut":
            data = data[:i]
        elif op == "insert":
            data = data[:i] + bytes([b]) + data[i:]
        elif op == "line":  # a whole line replaced by a hostile one
            start = data.rfind(b"\n", 0, i) + 1
            end = data.find(b"\n", i)
            data = data[:start] + TEXT_LINES[b % len(TEXT_LINES)] + (data[end:] if end >= 0 else b"")
        elif op == "dup" and data:  # a line repeated
            start = data.rfind(b"\n", 0, i) + 1
            end = data.find(b"\n", i)
            end = len(data) if end < 0 else end + 1
            data = data[:end] + data[start:end] + data[end:]
    return data


def check(path: Path, run) -> None:
    """``run()`` parses ``path``: it may fail only with a DatasetFormatError naming the file."""
    try:
        result = run()
    except DatasetFormatError as exc:
        assert str(path) in str(exc), f"the error does not name the file: {exc}"
        return
    for s in getattr(result, "scenarios", []):  # a parse: finite and plausible, or it should have failed
        assert np.isfinite(s.hist_xy_m).all() and s.hist_xy_m.shape[-1] == 2
        assert np.abs(s.hist_xy_m).max() <= 1e7
    for track in getattr(result, "tracks", []):  # the tracks the physical limits are computed from
        assert np.isfinite(track).all() and np.abs(track).max() <= 1e7


@pytest.fixture(scope="module")
def av1_file(tmp_path_factory):
    d = tmp_path_factory.mktemp("fuzz-av1")
    sc = fx.write_av1_scenario(d / "1.csv", np.random.default_rng(0))
    return sc.path.read_bytes()


@pytest.fixture(scope="module")
def apollo_file(tmp_path_factory):
    d = tmp_path_factory.mktemp("fuzz-apollo")
    f = fx.write_apollo_txt(d / "prediction_train" / "result_1_1_frame.txt", fx.apollo_rows(np.random.default_rng(1)))
    return f.path.read_bytes()


@pytest.fixture(scope="module")
def av2_scenario(tmp_path_factory):
    root = tmp_path_factory.mktemp("fuzz-av2") / "av2"
    (sc,) = fx.write_av2_root(root, "train", 1, seed=2, num_tracks=8, num_roads=2, segments=3, points=(6, 9))
    return root, sc.parquet.read_bytes(), sc.map_json.read_bytes(), sc


@FUZZ
@given(edits=EDITS)
def test_fuzzed_argoverse1_csv(tmp_path, av1_file, edits):
    path = tmp_path / "1.csv"
    path.write_bytes(corrupt(av1_file, edits))
    ctx = a1.Context(tmp_path, True, False, 2, 80.0, ())
    check(path, lambda: a1.parse(path, ctx))


@FUZZ
@given(edits=EDITS)
def test_fuzzed_apolloscape_txt(tmp_path, apollo_file, edits):
    path = tmp_path / "prediction_train" / "result_1_1_frame.txt"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(corrupt(apollo_file, edits))
    check(path, lambda: ap.parse(path, ap.Context(tmp_path, True, 1)))


@FUZZ
@given(edits=EDITS, target=st.sampled_from(["parquet", "map"]))
def test_fuzzed_argoverse2_scenario(av2_scenario, edits, target):
    root, parquet, map_json, sc = av2_scenario
    try:
        (sc.parquet if target == "parquet" else sc.map_json).write_bytes(
            corrupt(parquet if target == "parquet" else map_json, edits))
        check(sc.parquet if target == "parquet" else sc.map_json,
              lambda: a2.parse_checked(sc.parquet, a2.Context(root, True, True, 2)))
    finally:
        sc.parquet.write_bytes(parquet)
        sc.map_json.write_bytes(map_json)
