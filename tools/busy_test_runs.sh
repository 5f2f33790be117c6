#!/usr/bin/env bash
# The suite under load, as issue 18 checks it: N fresh clones of this repository, one after the other, each
# `make test` (set-up included) while `yes > /dev/null` keeps one core busy; a line per run in OUT/summary.txt,
# each run's whole output in OUT/<k>.log. Stops at the first failing run.
#   tools/busy_test_runs.sh [N=5] [OUT=/tmp/busy_runs]
# Extra pytest options through PYTEST_ADDOPTS (e.g. PYTEST_ADDOPTS=--durations=30).
set -uo pipefail
n=${1:-5}
out=${2:-/tmp/busy_runs}
repo=$(cd "$(dirname "$0")/.." && pwd)
mkdir -p "$out"
for k in $(seq 1 "$n"); do
  dir="$out/clone$k"
  rm -rf "$dir" && git clone -q "$repo" "$dir" || exit 2
  yes > /dev/null &
  busy=$!
  start=$(date +%s)
  (cd "$dir" && make test) > "$out/$k.log" 2>&1
  rc=$?
  kill "$busy"
  echo "run $k rc=$rc total_s=$(( $(date +%s) - start )) commit=$(git -C "$dir" rev-parse --short HEAD) $(tail -1 "$out/$k.log")" \
    | tee -a "$out/summary.txt"
  [ "$rc" -eq 0 ] || exit 1
done
