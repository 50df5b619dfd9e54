#!/usr/bin/env bash
# CI step: every committed results folder rebuilt from its run export (byte for byte but the time
# stamp), and the smoke results regenerated from scratch and compared number by number (1e-3).
# Run by .ci/run and by .github/workflows/ci.yml. Commit first: the tables refuse a dirty tree.
# The folders are checked side by side (each check is one process on one core most of the time:
# on two cores the step takes its longest folder's time, not their sum); each folder's output is
# printed whole, in order, and the step fails if any check does.
set -euo pipefail
cd "$(dirname "$0")/.."
logs=$(mktemp -d)
trap 'rm -rf "$logs"' EXIT
names=()
pids=()
for dir in results/*/; do
  name=$(basename "$dir")
  [ -f "$dir/meta.json" ] || continue
  if [ "$name" = smoke ]; then
    bash scripts/check_results.sh smoke --regenerate > "$logs/$name.log" 2>&1 &
  else
    bash scripts/check_results.sh "$name" > "$logs/$name.log" 2>&1 &
  fi
  names+=("$name")
  pids+=("$!")
done
failed=0
for i in "${!names[@]}"; do
  rc=0
  wait "${pids[$i]}" || rc=$?
  cat "$logs/${names[$i]}.log"
  if [ "$rc" -eq 0 ]; then
    echo "results/${names[$i]}: ok"
  else
    echo "results/${names[$i]}: FAILED (rc $rc)"
    failed=1
  fi
done
exit "$failed"
