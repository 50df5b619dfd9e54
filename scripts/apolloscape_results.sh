#!/usr/bin/env bash
# Reproduce results/apolloscape from the ApolloScape Trajectory release, in one command:
#
#     bash scripts/apolloscape_results.sh /path/to/apolloscape [OUT]
#
# /path/to/apolloscape holds prediction_train/result_*_frame.txt (docs/DATA.md, "Datasets"). It runs the
# real preset's matrix (LaneGCN's nine defenses and ssat-benign, three train attacks, seeds 0-2, both
# evaluation settings; resumable: an interrupted run continues where it stopped), the
# Trajectron++-style predictor's original model for Table 1, and writes the tables, figures, claims,
# cards and leaderboard with their run export into OUT (default results/apolloscape). Its cost
# on two CPU cores from an empty cache is measured in results/apolloscape/README.md ("How it was
# made, and what it cost"). Where the release's SHA256SUMS is there, it is checked first.
# The store and cache are the usual ones (MLFLOW_TRACKING_URI, TRAJROBUST_CACHE); extra arguments
# after OUT go to both bench matrix calls (e.g. --device cuda, --jobs 4, --quiet); those that name
# another preset, data, grid, store or cache are refused (bench tables would not read those cells).
# One Ctrl-C or SIGTERM stops both calls.
set -euo pipefail
usage="usage: bash scripts/apolloscape_results.sh /path/to/apolloscape [OUT] [bench matrix options]"
if [ $# -lt 1 ] || [ -z "$1" ]; then
  echo "$usage" >&2
  exit 2
fi
root=$1
out=results/apolloscape
if [ $# -ge 2 ]; then
  out=$2
  [ -n "$out" ] || { echo "OUT is empty: give a folder, or leave it out for results/apolloscape" >&2; exit 2; }
  shift 2
else
  shift
fi
case "$out" in
  -*) echo "OUT is '$out': give OUT (or results/apolloscape) before the bench matrix options" >&2; exit 2 ;;
esac
# Options that would make the matrices compute other cells than the tables read (another preset,
# store or cache), or override the Trajectron++ call's own models and defenses, are refused: the
# store and cache come from MLFLOW_TRACKING_URI and TRAJROBUST_CACHE, which every call reads.
plan_only=0
for arg in "$@"; do
  case "${arg%%=*}" in
    --plan) plan_only=1 ;;  # the matrices only print their plans: nothing to tabulate after them
    --dataset|--root|--models|--defenses|--train-attacks|--test-attacks|--preset|--set|--label-fraction|--tau|--splits|--on-error)
      echo "$arg: this script sets that itself (it reproduces results/apolloscape); run bench matrix and bench tables yourself for another grid" >&2
      exit 2 ;;
    --tracking-uri|--cache-dir)
      echo "$arg: set MLFLOW_TRACKING_URI or TRAJROBUST_CACHE instead, so that bench tables reads the same store and cache" >&2
      exit 2 ;;
  esac
done
if [ -e "$out" ] && [ ! -d "$out" ]; then
  echo "OUT $out is a file: give a folder" >&2
  exit 2
elif [ -d "$out" ] && [ -n "$(ls -A "$out")" ] && [ ! -f "$out/meta.json" ]; then
  # bench tables would refuse it, but only after the matrix: say so before two hours of work
  echo "OUT $out is a non-empty folder that bench tables did not write (no meta.json): give an empty or new folder" >&2
  exit 2
fi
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
  # the adapter reads every prediction_train/*.txt, so a file the sums do not list changes the data too
  extra=$(cd "$root" && comm -13 <(sed -E 's/^[0-9a-f]+ [ *]?//' SHA256SUMS | sort) \
            <(find prediction_train -maxdepth 1 -name '*.txt' | sort))
  if [ -n "$extra" ]; then
    echo "$root: files that its SHA256SUMS does not list (a changed release): $(echo $extra)" >&2
    exit 2
  fi
else
  echo "note: $root has no SHA256SUMS; the files are used unchecked" >&2
fi
# The Trajectron++ cells run beside LaneGCN's grid in a process of their own (one worker), so no
# core idles while the grid's last cells finish. Both parse the release into the cache on their own
# at first (its writes are atomic: the same split twice is a few seconds lost, never a torn file).
# Each call runs in a session of its own (setsid, where there is one), so that one Ctrl-C or SIGTERM
# of this script stops both calls and their worker processes, not the script alone.
spawn=()
command -v setsid > /dev/null && spawn=(setsid)
grid="" traj=""
stop() {
  for pid in $grid $traj; do
    kill -TERM -- "-$pid" 2> /dev/null || kill -TERM "$pid" 2> /dev/null || true
  done
}
trap 'stop; exit 130' INT
trap 'stop; exit 143' TERM
${spawn[@]+"${spawn[@]}"} bench matrix --dataset apolloscape --root "$root" --preset real --seeds 0,1,2 "$@" &
grid=$!
${spawn[@]+"${spawn[@]}"} bench matrix --dataset apolloscape --root "$root" --preset real --seeds 0,1,2 --models trajectron \
  --defenses original --executor sequential "$@" &
traj=$!
trajectron=0
wait "$traj" || trajectron=$?
grid_rc=0
wait "$grid" || grid_rc=$?
grid="" traj=""
if [ "$grid_rc" -ne 0 ] || [ "$trajectron" -ne 0 ]; then
  if [ "$grid_rc" -eq 2 ] || [ "$trajectron" -eq 2 ]; then  # bench's exit status for bad input
    echo "bench matrix refused its input (LaneGCN grid rc $grid_rc, Trajectron++ rc $trajectron): fix the error above, then run this again" >&2
  else
    echo "bench matrix failed (LaneGCN grid rc $grid_rc, Trajectron++ rc $trajectron); run this again to resume" >&2
  fi
  exit 1
fi
[ "$plan_only" -eq 0 ] || exit 0
bench tables --out "$out" --dataset apolloscape --preset real --export-runs
