#!/usr/bin/env bash
# Trains the shipped teachers (staged route, CPU) one seed after another for one env, in the
# background-friendly way: resumable (rerun continues), logs under runs/teachers/, and each
# finished teacher is copied to models/teachers/<env>_seed<N>.pt.
#   tools/train_teachers.sh cartpole 0 1 2 3 4
set -euo pipefail
cd "$(dirname "$0")/.."
env="$1"; shift
source .venv/bin/activate
mkdir -p runs/teachers models/teachers
for seed in "$@"; do
  out="runs/teachers/${env}_seed${seed}.pt"
  if [ ! -f "models/teachers/${env}_seed${seed}.pt" ]; then
    if [ ! -f "$out" ]; then
      vkd teacher --env "$env" --seed "$seed" --route staged --out "$out" --threads 1 >> "runs/teachers/${env}_seed${seed}.log" 2>&1
    fi
    cp "$out" "models/teachers/${env}_seed${seed}.pt"
  fi
done
