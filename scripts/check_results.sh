#!/usr/bin/env bash
# Regenerate results/<preset> in a temporary directory and compare it with the committed copy.
set -euo pipefail
cd "$(dirname "$0")/.."
preset=${1:-smoke}
if [ ! -d "results/$preset" ]; then
  echo "results/$preset is not committed yet: nothing to compare" >&2
  exit 0
fi
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT
export TRAJROBUST_CACHE="$tmp/cache" MLFLOW_TRACKING_URI="sqlite:///$tmp/mlflow.db"
bench matrix --dataset synthetic --preset "$preset" --quiet
bench tables --out "$tmp/out" --dataset synthetic --preset "$preset"
python3 -m trajrobust.tracking.compare "results/$preset" "$tmp/out" --tol 1e-3
