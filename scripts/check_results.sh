#!/usr/bin/env bash
# Check the committed results/<preset> (CI; commit before running it, the tables refuse a dirty tree):
# 1. rebuilt from its committed run export (results/<preset>/runs, seconds): byte for byte but the
#    time stamp;
# 2. with --regenerate, also regenerated from scratch (a fresh matrix in a temporary store and
#    cache): every number of the CSVs and leaderboard entries within 1e-3.
set -euo pipefail
cd "$(dirname "$0")/.."
preset=${1:-smoke}
regenerate=${2:-}
if [ ! -d "results/$preset" ]; then
  echo "results/$preset is not committed yet: nothing to compare" >&2
  exit 0
fi
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT
if [ ! -f "results/$preset/runs/manifest.json" ]; then
  echo "results/$preset/runs is missing: write it with bench tables --export-runs" >&2
  exit 1
fi
bench tables --from "results/$preset/runs" --out "$tmp/rebuilt" --preset "$preset" > /dev/null
python3 -m trajrobust.tracking.compare "results/$preset" "$tmp/rebuilt" --exact
if [ "$regenerate" = "--regenerate" ]; then
  export TRAJROBUST_CACHE="$tmp/cache" MLFLOW_TRACKING_URI="sqlite:///$tmp/mlflow.db"
  bench matrix --dataset synthetic --preset "$preset" --quiet
  # the cells of a working tree with uncommitted changes are allowed here: only numbers are compared
  bench tables --out "$tmp/out" --dataset synthetic --preset "$preset" --allow-dirty > /dev/null
  python3 -m trajrobust.tracking.compare "results/$preset" "$tmp/out" --tol 1e-3
fi
