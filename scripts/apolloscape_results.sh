#!/usr/bin/env bash
# Reproduce results/apolloscape from the ApolloScape Trajectory release, in one command:
#
#     bash scripts/apolloscape_results.sh /path/to/apolloscape [OUT]
#
# /path/to/apolloscape holds prediction_train/result_*_frame.txt (README, "Datasets"). It runs the
# real preset's matrix (LaneGCN's nine defenses and ssat-benign, three train attacks, seeds 0-2, both
# evaluation settings; resumable: an interrupted run continues where it stopped), the
# Trajectron++-style predictor's original model for Table 1, and writes the tables, figures, claims,
# cards and leaderboard with their run export into OUT (default results/apolloscape). About 1.5-2
# hours on two CPU cores from an empty cache (results/apolloscape/README.md says where it goes).
# The store and cache are the usual ones (MLFLOW_TRACKING_URI, TRAJROBUST_CACHE); extra arguments
# after OUT go to both bench matrix calls (e.g. --device cuda).
set -euo pipefail
root=${1:?usage: bash scripts/apolloscape_results.sh /path/to/apolloscape [OUT] [bench matrix options]}
out=${2:-results/apolloscape}
shift $(( $# >= 2 ? 2 : 1 ))
if [ ! -d "$root/prediction_train" ]; then
  echo "$root has no prediction_train/ folder: give the folder of the ApolloScape Trajectory release" >&2
  exit 2
fi
bench matrix --dataset apolloscape --root "$root" --preset real --seeds 0,1,2 "$@"
bench matrix --dataset apolloscape --root "$root" --preset real --seeds 0,1,2 --models trajectron \
  --defenses original "$@"
bench tables --out "$out" --dataset apolloscape --preset real --export-runs
