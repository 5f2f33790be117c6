#!/usr/bin/env bash
# Trains the shipped teachers (staged route, CPU), one seed after another for one env:
# resumable (a rerun continues from the work files), logs under runs/teachers/, each finished
# teacher that reaches its target copied to models/teachers/<env>_seed<N>.pt with its training log. Several chains may run
# at once (e.g. seeds "1 2" and "4 3"): a seed being trained by one is skipped by the others.
#   tools/train_teachers.sh cartpole 0 1 2 3 4
set -euo pipefail
cd "$(dirname "$0")/.."
env="$1"; shift
source .venv/bin/activate
mkdir -p runs/teachers models/teachers
for seed in "$@"; do
  name="${env}_seed${seed}"
  [ -f "models/teachers/${name}.pt" ] && continue
  mkdir "runs/teachers/${name}.lock" 2>/dev/null || { echo "skip ${name}: another chain trains it"; continue; }
  trap 'rmdir "runs/teachers/${name}.lock" 2>/dev/null || true' EXIT
  if [ ! -f "runs/teachers/${name}.pt" ]; then
    vkd teacher --env "$env" --seed "$seed" --route staged --out "runs/teachers/${name}.pt" --threads 1 \
      >> "runs/teachers/${name}.log" 2>&1
  fi
  if ! grep -q '"event": "done".*"solved": true' "runs/teachers/${name}.pt.work/log.jsonl"; then
    echo "not shipped: ${name} finished below its target (see runs/teachers/${name}.log)" >&2
    rmdir "runs/teachers/${name}.lock"; continue
  fi
  cp "runs/teachers/${name}.pt" "models/teachers/${name}.pt"
  cp "runs/teachers/${name}.pt.work/log.jsonl" "models/teachers/${name}.train.jsonl"
  rmdir "runs/teachers/${name}.lock"
done
