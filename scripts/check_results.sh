#!/usr/bin/env bash
# Check the committed results/<name> (CI; commit before running it, the tables refuse a dirty tree).
# <name> is a preset (smoke, quick) or another folder (apolloscape), whose preset and dataset are
# read from its meta.json:
# 1. rebuilt from its committed run export (results/<preset>/runs, seconds): byte for byte but the
#    time stamp;
# 2. with --regenerate, also regenerated from scratch (a fresh matrix in a temporary store and
#    cache): every number of the CSVs and leaderboard entries within 1e-3 on the kind of machine
#    that made them (results/<name>/machine.txt), the structure only on another.
set -euo pipefail
cd "$(dirname "$0")/.."
name=${1:-smoke}
regenerate=${2:-}
if [ ! -d "results/$name" ]; then
  echo "results/$name is not committed yet: nothing to compare" >&2
  exit 0
fi
preset=$(python3 -c "import json, sys; print(json.load(open(sys.argv[1]))['preset'])" "results/$name/meta.json")
dataset=$(python3 -c "import json, sys; print(json.load(open(sys.argv[1]))['datasets'][0])" "results/$name/meta.json")
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT
if [ ! -f "results/$name/runs/manifest.json" ]; then
  echo "results/$name/runs is missing: write it with bench tables --export-runs" >&2
  exit 1
fi
# --allow-mixed: a folder a submission was merged into holds cells of several commits (its
# provenance lines list them); the byte comparison below still catches any other difference
bench tables --from "results/$name/runs" --out "$tmp/rebuilt" --preset "$preset" --allow-mixed > /dev/null
python3 -m trajrobust.report.compare "results/$name" "$tmp/rebuilt" --exact
if [ "$regenerate" = "--regenerate" ]; then
  export TRAJROBUST_CACHE="$tmp/cache" MLFLOW_TRACKING_URI="sqlite:///$tmp/mlflow.db"
  if [ "$dataset" != synthetic ]; then
    echo "--regenerate runs the embedded synthetic world only (results/$name is $dataset)" >&2
    exit 2
  fi
  bench matrix --dataset synthetic --preset "$preset" --quiet
  # the cells of a working tree with uncommitted changes are allowed here: only numbers are compared
  bench tables --out "$tmp/out" --dataset synthetic --preset "$preset" --allow-dirty > /dev/null
  # exact to 1e-3 on the kind of machine that made the committed numbers; on another CPU a trained
  # model is another draw (docs/DETERMINISM.md: quick seed 0 moved by a median 1.4 seed standard
  # deviations), so there only the structure, keys and labels are compared, not the numbers
  here=$(python3 -c "import trajrobust, platform, torch; print(platform.machine(), torch.backends.cpu.get_cpu_capability())")  # trajrobust first: the kernels it pins
  made=$(cat "results/$name/machine.txt" 2>/dev/null || echo unknown)
  if [ "$here" = "$made" ]; then
    python3 -m trajrobust.report.compare "results/$name" "$tmp/out" --tol 1e-3
  else
    echo "results/$name was made on '$made', this machine is '$here': numbers not compared (docs/DETERMINISM.md)"
    python3 -m trajrobust.report.compare "results/$name" "$tmp/out" --tol inf
  fi
fi
