#!/usr/bin/env bash
# Reproduce results/apolloscape from the ApolloScape Trajectory release, in one command:
#
#     bash scripts/apolloscape_results.sh /path/to/apolloscape [OUT]
#
# /path/to/apolloscape holds prediction_train/result_*_frame.txt (README, "Datasets"). It runs the
# real preset's matrix (LaneGCN's nine defenses and ssat-benign, three train attacks, seeds 0-2, both
# evaluation settings; resumable: an interrupted run continues where it stopped), the
# Trajectron++-style predictor's original model for Table 1, and writes the tables, figures, claims,
# cards and leaderboard with their run export into OUT (default results/apolloscape). Its cost
# on two CPU cores from an empty cache is measured in results/apolloscape/README.md ("How it was
# made, and what it cost"). Where the release's SHA256SUMS is there, it is checked first.
# The store and cache are the usual ones (MLFLOW_TRACKING_URI, TRAJROBUST_CACHE); extra arguments
# after OUT go to both bench matrix calls (e.g. --device cuda).
set -euo pipefail
root=${1:?usage: bash scripts/apolloscape_results.sh /path/to/apolloscape [OUT] [bench matrix options]}
out=${2:-results/apolloscape}
shift $(( $# >= 2 ? 2 : 1 ))
case "$out" in
  -*) echo "OUT is '$out': give OUT (or results/apolloscape) before the bench matrix options" >&2; exit 2 ;;
esac
if [ ! -e "$root" ]; then
  echo "$root: no such folder: give the folder of the ApolloScape Trajectory release" >&2
  exit 2
elif [ ! -d "$root" ]; then
  echo "$root: is a file, not a folder: give the folder of the ApolloScape Trajectory release" >&2
  exit 2
elif [ ! -d "$root/prediction_train" ]; then
  echo "$root has no prediction_train/ folder: give the folder of the ApolloScape Trajectory release" >&2
  exit 2
fi
if [ -f "$root/SHA256SUMS" ]; then  # a partial or changed release would run the whole matrix on it
  if ! (cd "$root" && sha256sum -c --quiet SHA256SUMS); then
    echo "$root: files differ from its SHA256SUMS (above): a partial or changed release" >&2
    exit 2
  fi
else
  echo "note: $root has no SHA256SUMS; the files are used unchecked" >&2
fi
# The Trajectron++ cells run beside LaneGCN's grid in a process of their own (one worker), so no
# core idles while the grid's last cells finish. Both parse the release into the cache on their own
# at first (its writes are atomic: the same split twice is a few seconds lost, never a torn file).
bench matrix --dataset apolloscape --root "$root" --preset real --seeds 0,1,2 "$@" &
grid=$!
trajectron=0
bench matrix --dataset apolloscape --root "$root" --preset real --seeds 0,1,2 --models trajectron \
  --defenses original --executor sequential "$@" || trajectron=$?
grid_rc=0
wait "$grid" || grid_rc=$?
if [ "$grid_rc" -ne 0 ] || [ "$trajectron" -ne 0 ]; then
  echo "bench matrix failed (LaneGCN grid rc $grid_rc, Trajectron++ rc $trajectron); run this again to resume" >&2
  exit 1
fi
bench tables --out "$out" --dataset apolloscape --preset real --export-runs
