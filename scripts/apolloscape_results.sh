#!/usr/bin/env bash
# Reproduce results/apolloscape from the ApolloScape Trajectory release, in one command:
#
#     bash scripts/apolloscape_results.sh /path/to/apolloscape [OUT]
#
# /path/to/apolloscape holds prediction_train/result_*_frame.txt (README, "Datasets"). It runs the
# real preset's matrix (LaneGCN's nine defenses and ssat-benign, three train attacks, seeds 0-2, both
# evaluation settings; resumable: an interrupted run continues where it stopped), the
# Trajectron++-style predictor's original model for Table 1, and writes the tables, figures, claims,
# cards and leaderboard with their run export into OUT (default results/apolloscape). About 2.5
# hours on two CPU cores from an empty cache (139 min of running measured; results/apolloscape/
# README.md says where it goes). Where the release's SHA256SUMS is there, it is checked first.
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
bench matrix --dataset apolloscape --root "$root" --preset real --seeds 0,1,2 "$@"
bench matrix --dataset apolloscape --root "$root" --preset real --seeds 0,1,2 --models trajectron \
  --defenses original "$@"
bench tables --out "$out" --dataset apolloscape --preset real --export-runs
