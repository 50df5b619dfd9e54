#!/usr/bin/env bash
# CI step: the leaderboard site, one self-contained DIR/index.html (the workflow uploads it as an
# artifact; it needs no other file). Usage: build_site.sh [DIR]
# With TRAJROBUST_REBUILT=FILE (written by scripts/ci_results.sh), it publishes only the cards of the
# results folders CI rebuilt from their exports, each with a verification record that still holds
# (bench verify --record: the card's and its export's SHA-256); the page and the log say what was
# left out and why. Without it, every committed card, each marked verified or not.
set -euo pipefail
cd "$(dirname "$0")/.."
out=${1:-site}
if [ -n "${TRAJROBUST_REBUILT:-}" ]; then
  bench leaderboard --site "$out" --cards results --rebuilt "$TRAJROBUST_REBUILT"
else
  bench leaderboard --site "$out" --cards results
fi
test -s "$out/index.html"
