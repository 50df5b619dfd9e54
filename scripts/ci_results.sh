#!/usr/bin/env bash
# CI step: every committed results folder rebuilt from its run export (byte for byte but the time
# stamp), and the smoke results regenerated from scratch and compared number by number (1e-3).
# Run by .ci/run and by .github/workflows/ci.yml. Commit first: the tables refuse a dirty tree.
set -euo pipefail
cd "$(dirname "$0")/.."
for dir in results/*/; do
  name=$(basename "$dir")
  [ -f "$dir/meta.json" ] || continue
  if [ "$name" = smoke ]; then
    bash scripts/check_results.sh smoke --regenerate
  else
    bash scripts/check_results.sh "$name"
  fi
  echo "results/$name: ok"
done
