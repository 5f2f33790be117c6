#!/usr/bin/env bash
# Runs the paper's main grid (configs/paper_main.yaml -> runs/paper -> docs/results) and the budget
# study (configs/paper_budget.yaml -> runs/budget -> docs/results/budget) for the given envs, resumable,
# and rebuilds both reports.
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
vkd report runs/budget --out docs/results/budget
echo "grid wall time for $*: $(( $(date +%s) - start )) s"
