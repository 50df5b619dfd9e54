#!/usr/bin/env bash
# CI step: bench verify on the leaderboard entries a pull request puts in question.
#   bash scripts/ci_verify.sh BASE_REF        # the cards changed since BASE_REF (a pull request)
#   bash scripts/ci_verify.sh CARD [CARD...]  # these cards (.ci/run verifies one committed card)
#   BASE_REF=main bash scripts/ci_verify.sh   # the workflow's form: the cards changed since origin/main
# Which cards: python -m trajrobust.cichanges (git's names read NUL-separated, renames split; any
# change under a results folder verifies all its cards; a change to code that computes numbers,
# datasets/ included, verifies every committed card; a path under results/ outside a results
# folder fails). Exits non-zero on any failed check.
set -euo pipefail
cd "$(dirname "$0")/.."
if [ $# -eq 0 ] && [ -n "${BASE_REF:-}" ]; then
  set -- "origin/$BASE_REF"
fi
if [ $# -eq 0 ]; then
  echo "usage: $0 BASE_REF | CARD..." >&2
  exit 2
fi
cards=()
if [ $# -eq 1 ] && [ ! -f "$1" ]; then
  base=$1
  if ! git rev-parse --verify --quiet "$base" > /dev/null; then
    echo "$base: not a git revision here (fetch it first: git fetch origin $base)" >&2
    exit 2
  fi
  list=$(mktemp)
  trap 'rm -f "$list"' EXIT
  python3 -m trajrobust.cichanges "$base" > "$list"
  mapfile -d '' -t cards < "$list"
else
  cards=("$@")
fi
if [ ${#cards[@]} -eq 0 ]; then
  echo "no results folder and no code that computes numbers changed: nothing to verify"
  exit 0
fi
echo "verifying ${#cards[@]} card(s)"
bench verify --quiet -- "${cards[@]}"
