"""Benchmark of the Argoverse 2 adapter: first parse and cached reload, against a baseline revision.

    python scripts/bench_data.py [--n 200] [--rounds 3] [--repeats 5] [--baseline REV] [--workers 1]

Writes real-size fixture roots (``tests/fixtures_real.py``: 60 tracks x 110 steps, 150 lane segments)
in both map layouts: ``centerline`` (every lane has one) and ``boundaries`` (none has, as in the
released map archives: the adapter takes the midline of the two boundaries). Each round runs
``bench perf data --json`` on each root for this checkout and, with ``--baseline``, for that git
revision installed into a temporary folder, one after the other, so both see the same machine
load. Prints each run and the median over rounds of scenarios/s per core (first parse) and of the
reload speed-up, with the ratio to the baseline. Parsing uses one process unless ``--workers``.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
LAYOUTS = {"centerline": "all", "boundaries": "none"}

# runs ``bench`` from an installed copy of another revision: the editable install of this checkout
# sits on sys.meta_path and would otherwise win over any sys.path entry
_RUN_INSTALLED = """
import sys
sys.meta_path = [f for f in sys.meta_path if "editable" not in repr(f).lower()]
sys.path.insert(0, {target!r})
import trajrobust
assert trajrobust.__file__.startswith({target!r}), trajrobust.__file__
from trajrobust.cli import main
sys.argv = ["bench"] + sys.argv[1:]
sys.exit(main())
"""


def install_revision(rev: str, tmp: Path) -> Path:
    """``pip install --no-deps --target`` of the repository at ``rev``; returns the target folder."""
    src, target = tmp / "src", tmp / "baseline"
    subprocess.run(["git", "-C", str(REPO), "worktree", "add", "--detach", str(src), rev], check=True,
                   capture_output=True)
    try:
        subprocess.run([sys.executable, "-m", "pip", "install", "-q", "--no-deps", "--no-build-isolation",
                        "--target", str(target), str(src)], check=True)
    finally:
        subprocess.run(["git", "-C", str(REPO), "worktree", "remove", "--force", str(src)], check=True)
    return target


def perf(root: Path, repeats: int, workers: int, baseline: Path | None) -> dict:
    args = ["perf", "data", "--dataset", "argoverse2", "--root", str(root), "--split", "train",
            "--repeats", str(repeats), "--json"]
    cmd = ([sys.executable, "-c", _RUN_INSTALLED.format(target=str(baseline))] if baseline
           else [sys.executable, "-m", "trajrobust.cli"]) + args
    env = {**os.environ, "TRAJROBUST_DATA_WORKERS": str(workers)}
    out = subprocess.run(cmd, check=True, capture_output=True, text=True, env=env).stdout
    return json.loads(out[out.index("{"):])


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--n", type=int, default=200, help="scenarios per fixture root")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--repeats", type=int, default=5, help="runs per figure inside bench perf data")
    ap.add_argument("--workers", type=int, default=1, help="parsing processes (TRAJROBUST_DATA_WORKERS)")
    ap.add_argument("--baseline", help="git revision to compare with, e.g. HEAD~3")
    args = ap.parse_args(argv)
    sys.path.insert(0, str(REPO / "tests"))
    import fixtures_real

    with tempfile.TemporaryDirectory(prefix="trajrobust-bench-data-") as tmp_name:
        tmp = Path(tmp_name)
        roots = {}
        for name, centerline in LAYOUTS.items():
            roots[name] = tmp / name / "root"
            fixtures_real.write_av2_root(roots[name], "train", args.n, seed=0, centerline=centerline)
        baseline = install_revision(args.baseline, tmp) if args.baseline else None
        versions = {"this checkout": None, **({f"baseline {args.baseline}": baseline} if baseline else {})}
        runs: dict[tuple[str, str], list[dict]] = {}
        for r in range(args.rounds):
            for name, root in roots.items():
                for version, target in versions.items():
                    res = perf(root, args.repeats, args.workers, target)
                    runs.setdefault((name, version), []).append(res)
                    print(f"round {r + 1} {name:10s} {version:20s} first parse {res['first_parse_per_core']:6.1f} "
                          f"scen/s per core ({res['first_parse_per_cpu_s']:6.1f} per CPU-s), reload "
                          f"{res['reload_speedup']:5.1f}x faster", flush=True)
    print(f"\nmedian over {args.rounds} rounds ({args.n} scenarios, {args.workers} parsing process(es), "
          f"each figure itself a median of {args.repeats}):")
    for name in roots:
        medians = {}
        for version in versions:
            rs = runs[(name, version)]
            medians[version] = statistics.median(x["first_parse_per_core"] for x in rs)
            reload = statistics.median(x["reload_speedup"] for x in rs)
            print(f"  {name:10s} {version:20s} first parse {medians[version]:6.1f} scen/s per core, "
                  f"reload {reload:5.1f}x")
        if baseline:
            ratio = medians["this checkout"] / medians[f"baseline {args.baseline}"]
            print(f"  {name:10s} this checkout / baseline: {ratio:.2f}x")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
