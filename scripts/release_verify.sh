#!/usr/bin/env bash
# The maintainers' release step: bench verify --record on every committed card of the results
# folders given (default: every results folder), so the site shows each as verified, by which
# commit, on what machine. Commit first (a record names the verifier's commit; a dirty tree is
# recorded as such), then commit the <card>.verified.json files it writes:
#   bash scripts/release_verify.sh results/quick results/apolloscape   # ApolloScape: --root needed
#   git add results/*/leaderboard/*/*/*.verified.json && git commit -m "verification records"
# Extra arguments after -- go to bench verify (e.g. -- --sample 16, or -- --root /data/apolloscape).
# A card that fails gets no record (and an earlier record of it stops holding once the card or its
# export changes). Exits non-zero if any card fails.
set -euo pipefail
cd "$(dirname "$0")/.."
folders=()
while [ $# -gt 0 ] && [ "$1" != "--" ]; do folders+=("$1"); shift; done
[ "${1:-}" = "--" ] && shift
if [ ${#folders[@]} -eq 0 ]; then
  for dir in results/*/; do [ -f "$dir/meta.json" ] && folders+=("${dir%/}"); done
fi
cards=()
for f in "${folders[@]}"; do
  while IFS= read -r -d '' c; do cards+=("$c"); done < <(find "$f/leaderboard" -name '*.json' ! -name '*.verified.json' -print0 | sort -z)
done
echo "verifying ${#cards[@]} card(s) of ${folders[*]}, writing a record for each that passes"
bench verify --record "$@" -- "${cards[@]}"
