"""One instruction set for every numeric library's CPU kernels, so one configuration trains one
set of weights on every x86-64 CPU with AVX2 or later (docs/DETERMINISM.md).

torch/ATen, oneDNN, MKL, OpenBLAS and numpy each pick their kernels from the CPU they find: on an
AVX-512 machine their reductions add in another order than on an AVX2 one, the last bits differ,
and training carries those bits into another model. :func:`pin` holds them all to AVX2 through
the variables each library reads when it loads; ``trajrobust/__init__.py`` calls it before anything
imports torch or numpy. ``TRAJROBUST_KERNELS=native`` opts out (each library's own choice, faster
on newer CPUs); such runs are keyed apart (:func:`compute_tag`) and their cards say so.

A variable the user set already is left as it is; :func:`state` reports what is in force (and
checks numpy's and ATen's own view where they are loaded), and a run under anything but the pinned
set is keyed apart the same way. Off x86-64 (ARM) nothing is set: there is no AVX2 to pin to.
"""

from __future__ import annotations

import os
import platform
import sys
from importlib import metadata
from typing import Any

#: opt-out switch: "avx2" (default) or "native"
SWITCH = "TRAJROBUST_KERNELS"
MODES = ("avx2", "native")
X86 = ("x86_64", "amd64", "x64")
#: numpy's names of its AVX-512 dispatch targets: 2.4 groups them by x86-64 level, earlier releases
#: name each (a name numpy does not dispatch is only warned about)
NPY_AVX512_NAMES_2_4 = "X86_V4 AVX512_ICL AVX512_SPR"
NPY_AVX512_NAMES_OLD = "AVX512F AVX512CD AVX512_KNL AVX512_KNM AVX512_SKX AVX512_CLX AVX512_CNL AVX512_ICL AVX512_SPR"


def _numpy_names() -> str:
    try:
        major, minor = (int(x) for x in metadata.version("numpy").split(".")[:2])
    except (metadata.PackageNotFoundError, ValueError):
        return NPY_AVX512_NAMES_2_4
    return NPY_AVX512_NAMES_2_4 if (major, minor) >= (2, 4) else NPY_AVX512_NAMES_OLD


#: what each library reads when it loads, and the value that holds it to AVX2
PINNED: dict[str, str] = {
    "ATEN_CPU_CAPABILITY": "avx2",  # torch's own kernels (read at the first kernel torch runs)
    "MKL_ENABLE_INSTRUCTIONS": "AVX2",  # torch's BLAS/LAPACK (MKL, statically linked; at its first call)
    "ONEDNN_MAX_CPU_ISA": "AVX2",  # torch's oneDNN convolutions and matmuls (at its first primitive)
    "OPENBLAS_CORETYPE": "Haswell",  # numpy's and scipy's OpenBLAS: the AVX2 kernels (when numpy loads)
    "NPY_DISABLE_CPU_FEATURES": _numpy_names(),  # numpy's own SIMD loops (when numpy loads)
}
#: numpy reads its two variables when it is imported; torch reads its three lazily (a torch imported
#: first but not yet used is still pinned; :func:`state` checks ATen's capability itself)
NUMPY_VARS = ("OPENBLAS_CORETYPE", "NPY_DISABLE_CPU_FEATURES")

_late: set[str] = set()  # libraries that loaded before pin() could set their variables
_pinned_once = False
_warned = False


def mode() -> str:
    """The requested kernel mode (``TRAJROBUST_KERNELS``, default ``avx2``)."""
    value = os.environ.get(SWITCH, "avx2").strip().lower() or "avx2"
    if value not in MODES:
        raise ValueError(f"{SWITCH}={os.environ.get(SWITCH)!r}: valid values are {', '.join(MODES)}")
    return value


def on_x86() -> bool:
    return platform.machine().lower() in X86


def pin() -> None:
    """Set the pinned variables (where unset) unless ``TRAJROBUST_KERNELS=native`` or off x86-64.
    Idempotent. numpy imported before the first call keeps what its environment then held: it
    counts as late unless that environment already was the pinned one (a child process inherits it)."""
    global _pinned_once
    if mode() == "native" or not on_x86():
        return
    if not _pinned_once:
        if "numpy" in sys.modules and any(os.environ.get(n) != PINNED[n] for n in NUMPY_VARS):
            _late.add("numpy")
        _pinned_once = True
    for name, value in PINNED.items():
        os.environ.setdefault(name, value)


def _numpy_avx512_on() -> bool | None:
    """Whether numpy (if loaded) runs any AVX-512 dispatch target (None: not loaded or unknown)."""
    np = sys.modules.get("numpy")
    if np is None:
        return None
    umath = getattr(getattr(np, "_core", None), "_multiarray_umath", None) or \
        getattr(getattr(np, "core", None), "_multiarray_umath", None)
    features = getattr(umath, "__cpu_features__", None)
    dispatch = getattr(umath, "__cpu_dispatch__", None)
    if not isinstance(features, dict) or dispatch is None:
        return None
    names = set(NPY_AVX512_NAMES_2_4.split()) | set(NPY_AVX512_NAMES_OLD.split())
    # the dispatch targets this numpy was built with, as enabled on this CPU after the variable
    return any(bool(features.get(t)) for t in dispatch if t in names)


def state() -> dict[str, Any]:
    """What is in force: the mode, each variable's value, the ATen capability torch reports (when
    torch is loaded), whether numpy runs AVX-512 loops (when loaded), and ``pinned``: every variable
    at its pinned value, nothing loaded too late, and the libraries' own view agreeing."""
    env = {name: os.environ.get(name) for name in PINNED}
    late = sorted(_late)
    pinned = (mode() == "avx2" and on_x86() and all(env[n] == v for n, v in PINNED.items()) and not late)
    out: dict[str, Any] = {"mode": mode(), "machine": platform.machine(), "pinned": pinned, "env": env,
                           "loaded_before_pin": late}
    avx512 = _numpy_avx512_on()
    if avx512 is not None:
        out["numpy_avx512"] = avx512
        if avx512:  # e.g. a numpy whose feature names are not the ones set
            out["pinned"] = False
    if "torch" in sys.modules:
        import torch  # only when loaded: importing it here would load it before the pin

        out["aten_capability"] = torch.backends.cpu.get_cpu_capability()
        if out["aten_capability"] != "AVX2":  # e.g. a CPU without AVX2: ATen falls back to its default
            out["pinned"] = False
    return out


def compute_tag(threads: int) -> str:
    """The run key's ``compute`` on a CPU: ``cpu-<threads>t`` under the pinned kernels (every key
    made before pinning was made on AVX2 machines, so it stays as it was), else with the kernel set
    in force appended, so a native run never shares a model key with a pinned one."""
    s = state()
    return f"cpu-{threads}t" if s["pinned"] else f"cpu-{threads}t-kernels-{describe(s)}"


def describe(s: dict[str, Any] | None = None) -> str:
    """One word for the kernel set in force: ``avx2`` (pinned) or e.g. ``native-AVX512``."""
    s = state() if s is None else s
    if s["pinned"]:
        return "avx2"
    cap = s.get("aten_capability")
    if cap is None:
        import torch  # describing a run: torch is needed now

        cap = torch.backends.cpu.get_cpu_capability()
    tag = f"{s['mode']}-{cap}" if on_x86() else f"native-{s['machine']}-{cap}"
    if s["loaded_before_pin"]:
        tag += "-late-" + "-".join(s["loaded_before_pin"])
    if s.get("numpy_avx512") and s["mode"] == "avx2" and not s["loaded_before_pin"]:
        tag += "-numpy-avx512"
    for n, v in PINNED.items():
        if n != "ATEN_CPU_CAPABILITY" and s["env"].get(n) not in (None, v):
            tag += f"-{n}={s['env'][n]}".replace(" ", "_")
    return tag


def warning() -> str | None:
    """What to tell a user whose kernels are not the pinned set although they did not opt out."""
    s = state()
    if s["pinned"] or s["mode"] == "native":
        return None
    if not on_x86():
        return (f"note: {s['machine']} is not x86-64: the CPU kernels are this machine's own, and this run's models "
                f"are keyed apart ({describe(s)}) (docs/DETERMINISM.md)")
    why = []
    if s["loaded_before_pin"]:
        why.append(f"{', '.join(s['loaded_before_pin'])} was imported before trajrobust (import trajrobust first)")
    why += [f"{n}={s['env'][n]!r} (pinned: {v!r})" for n, v in PINNED.items() if s["env"].get(n) != v]
    if s.get("numpy_avx512") and not s["loaded_before_pin"]:
        why.append("numpy still runs AVX-512 loops (its feature names differ from the ones set)")
    if s.get("aten_capability") not in (None, "AVX2") and s["env"].get("ATEN_CPU_CAPABILITY") == "avx2":
        why.append(f"torch runs {s['aten_capability']} kernels (this CPU has no AVX2, or torch ran before trajrobust)")
    return (f"note: the CPU kernels are not the pinned AVX2 set ({'; '.join(why)}): this run's models are keyed "
            f"apart ({describe(s)}) and will not match weights made elsewhere (docs/DETERMINISM.md)")


def warn_once() -> None:
    """Print :func:`warning` to stderr once per process (also under --quiet and in matrix workers:
    it explains why a run's keys differ)."""
    global _warned
    note = None if _warned else warning()
    if note:
        print(note, file=sys.stderr)
        _warned = True
