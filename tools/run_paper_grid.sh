#!/usr/bin/env bash
# Runs the paper's grid (configs/paper_main.yaml, then configs/paper_budget.yaml) for the given
# envs, resumable, logging to runs/paper_grid.log, and rebuilds the report in docs/results.
#   tools/run_paper_grid.sh acrobot cartpole        # jobs: $JOBS (default 1)
set -euo pipefail
cd "$(dirname "$0")/.."
source .venv/bin/activate
jobs="${JOBS:-1}"
start=$(date +%s)
for env in "$@"; do
  vkd sweep configs/paper_main.yaml --envs "$env" --jobs "$jobs"
  vkd sweep configs/paper_budget.yaml --envs "$env" --jobs "$jobs"
done
vkd report runs/paper --out docs/results
echo "grid wall time for $*: $(( $(date +%s) - start )) s"
