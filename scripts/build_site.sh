#!/usr/bin/env bash
# CI step: the leaderboard site from every committed card (results/*/leaderboard/...), one
# self-contained DIR/index.html (the workflow uploads it as an artifact; it needs no other file). Usage: build_site.sh [DIR]
set -euo pipefail
cd "$(dirname "$0")/.."
out=${1:-site}
bench leaderboard --site "$out" --cards results
test -s "$out/index.html"
