#!/usr/bin/env bash
# CI step: bench verify on the leaderboard entries a pull request adds or changes.
#   bash scripts/ci_verify.sh BASE_REF        # the cards changed since BASE_REF (a pull request)
#   bash scripts/ci_verify.sh CARD [CARD...]  # these cards (.ci/run verifies one committed card)
#   BASE_REF=main bash scripts/ci_verify.sh   # the workflow's form: the cards changed since origin/main
# A change to a defense, a plugin or the report code verifies every committed card that ships
# weights, since any of their numbers may move. Exits non-zero on any failed check.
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
  changed=$(git diff --name-only "$base"...HEAD)
  while IFS= read -r f; do
    case "$f" in
      results/*/leaderboard/*/*/*.verified.json) ;;
      results/*/leaderboard/*/*/*.json) [ -f "$f" ] && cards+=("$f") ;;
    esac
  done <<< "$changed"
  if grep -qE '^(defenses/|attacks/|bench/|tests/plugins/|pyproject.toml)' <<< "$changed"; then
    for dir in results/*/; do  # every committed card that ships weights
      [ -d "$dir/weights" ] || continue
      while IFS= read -r f; do cards+=("$f"); done < <(find "$dir/leaderboard" -name '*.json' ! -name '*.verified.json' | sort)
    done
  fi
else
  cards=("$@")
fi
if [ ${#cards[@]} -eq 0 ]; then
  echo "no card or plugin changed: nothing to verify"
  exit 0
fi
mapfile -t cards < <(printf '%s\n' "${cards[@]}" | sort -u)
echo "verifying ${#cards[@]} card(s)"
bench verify --quiet "${cards[@]}"
