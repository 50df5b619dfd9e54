"""One instruction set for every numeric library's CPU kernels (trajrobust.kernels): pinned to
AVX2 before torch and numpy load, recorded, keyed apart where it is not in force."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from trajrobust import kernels

HAS_AVX2 = " avx2 " in f" {Path('/proc/cpuinfo').read_text()} ".replace("\n", " ") if Path("/proc/cpuinfo").exists() \
    else False

PROBE = """
import json, sys
if sys.argv[1] == "numpy-first":
    import numpy
import trajrobust
from trajrobust import kernels
import numpy, torch
torch.ones(4).sum()
print(json.dumps({"state": kernels.state(), "tag": kernels.compute_tag(1), "warning": kernels.warning()}))
"""


def _probe(env: dict[str, str], order: str = "trajrobust-first") -> dict:
    clean = {k: v for k, v in os.environ.items() if k not in kernels.PINNED and k != kernels.SWITCH}
    out = subprocess.run([sys.executable, "-c", PROBE, order], env={**clean, **env}, capture_output=True, text=True,
                         timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    return json.loads(out.stdout.strip().splitlines()[-1])


@pytest.mark.skipif(not HAS_AVX2, reason="this CPU has no AVX2: the pinned set cannot hold here")
def test_importing_trajrobust_holds_every_library_to_avx2():
    got = _probe({})
    assert got["state"]["pinned"] and got["state"]["aten_capability"] == "AVX2"
    assert got["state"]["env"] == kernels.PINNED
    assert got["tag"] == "cpu-1t" and got["warning"] is None  # the key every AVX2 run has always had


def test_native_kernels_are_an_opt_out_keyed_apart():
    got = _probe({kernels.SWITCH: "native"})
    assert not got["state"]["pinned"] and got["state"]["mode"] == "native"
    assert got["tag"].startswith("cpu-1t-kernels-native-") and got["warning"] is None  # asked for: no warning
    assert all(v is None for v in got["state"]["env"].values())  # nothing set


def test_a_kernel_variable_the_user_set_is_kept_said_and_keyed_apart():
    got = _probe({"ATEN_CPU_CAPABILITY": "default"})
    assert got["state"]["aten_capability"] == "DEFAULT" and not got["state"]["pinned"]
    assert got["tag"] != "cpu-1t" and "DEFAULT" in got["tag"]
    assert "ATEN_CPU_CAPABILITY='default'" in got["warning"] and "keyed apart" in got["warning"]


def test_numpy_imported_before_trajrobust_is_not_pinned_and_says_so():
    got = _probe({}, order="numpy-first")
    assert got["state"]["loaded_before_pin"] == ["numpy"] and not got["state"]["pinned"]
    assert "import trajrobust first" in got["warning"] and got["tag"].endswith("late-numpy")


def test_a_bad_switch_value_is_an_error_naming_the_valid_ones():
    clean = {k: v for k, v in os.environ.items() if k != kernels.SWITCH}
    out = subprocess.run([sys.executable, "-c", "import trajrobust"], env={**clean, kernels.SWITCH: "fast"},
                         capture_output=True, text=True, timeout=120)
    assert out.returncode != 0 and "TRAJROBUST_KERNELS='fast'" in out.stderr and "avx2, native" in out.stderr


def test_runs_record_the_kernels_in_their_tags():
    from trajrobust.store import schema as S
    from trajrobust.store.provenance import environment_tags

    assert environment_tags("cpu")[S.tag("kernels")] == kernels.describe()


def test_numpy_first_in_a_child_that_inherited_the_pinned_environment_is_pinned():
    """A worker or script started from a pinned process may import numpy before trajrobust: its
    environment was already the pinned one when numpy loaded, so it is not keyed apart."""
    got = _probe(dict(kernels.PINNED), order="numpy-first")
    assert got["state"]["loaded_before_pin"] == [] and got["state"]["pinned"] and got["tag"] == "cpu-1t"


def test_bench_verify_re_creates_the_cards_key_on_other_kernels(tmp_path):
    """Evaluation is portable: a verifier on native kernels checks a pinned card against the card's
    own compute, not its machine's, and passes."""
    card = Path(__file__).resolve().parents[1] / "results" / "smoke" / "leaderboard" / "synthetic" / "smoke" / "original.json"
    clean = {k: v for k, v in os.environ.items() if k not in kernels.PINNED}
    out = subprocess.run([sys.executable, "-m", "trajrobust.cli", "verify", str(card), "--sample", "2", "--quiet",
                          "--cache-dir", str(tmp_path / "cache")], env={**clean, kernels.SWITCH: "native"},
                         capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, (out.stdout[-2000:], out.stderr[-2000:])
