#!/usr/bin/env bash
# CI step: every committed results folder rebuilt from its run export (byte for byte but the time
# stamp), and the smoke results regenerated from scratch and compared number by number (1e-3).
# Run by .ci/run and by .github/workflows/ci.yml. Commit first: the tables refuse a dirty tree.
# The folders are checked side by side (each check is one process on one core most of the time:
# on two cores the step takes its longest folder's time, not their sum); each folder's output is
# printed whole, in order, and the step fails if any check does. A folder under results/ without
# meta.json (one CI cannot rebuild) fails the step. With TRAJROBUST_REBUILT=FILE, the folders that
# rebuilt are written to FILE, one per line: build_site.sh publishes only their cards.
set -euo pipefail
cd "$(dirname "$0")/.."
logs=$(mktemp -d)
trap 'rm -rf "$logs"' EXIT
names=()
pids=()
for dir in results/*/; do
  name=$(basename "$dir")
  if [ ! -f "$dir/meta.json" ]; then
    echo "results/$name: not a results folder (no meta.json): CI cannot rebuild it from an export, so nothing in it is published; write it with bench tables --export-runs, or remove it" >&2
    failed_folders=1
    continue
  fi
  if [ "$name" = smoke ]; then
    bash scripts/check_results.sh smoke --regenerate > "$logs/$name.log" 2>&1 &
  else
    bash scripts/check_results.sh "$name" > "$logs/$name.log" 2>&1 &
  fi
  names+=("$name")
  pids+=("$!")
done
failed=${failed_folders:-0}
rebuilt=()
for i in "${!names[@]}"; do
  rc=0
  wait "${pids[$i]}" || rc=$?
  cat "$logs/${names[$i]}.log"
  if [ "$rc" -eq 0 ]; then
    echo "results/${names[$i]}: ok"
    rebuilt+=("results/${names[$i]}")
  else
    echo "results/${names[$i]}: FAILED (rc $rc)"
    failed=1
  fi
done
if [ -n "${TRAJROBUST_REBUILT:-}" ]; then
  printf '%s\n' "${rebuilt[@]}" > "$TRAJROBUST_REBUILT"
fi
exit "$failed"
