#!/usr/bin/env bash
# Fifth round (session 2): every cell continues from its own round-4 final checkpoint with the learning rate
# lowered again (1e-4), an evaluation every 1000 steps, 100k steps, into runs/tyre<T>_<layout>_r5.
# Usage: [TIMESTEPS=100000] bash scripts/train_round5.sh [a|b|both]
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/lanes.sh
run() {  # tyre layout
  train_cell "runs/tyre$1_$2_r5" "$1" "$2" --init-from "runs/tyre$1_$2_r4/checkpoints/model.zip" \
    --timesteps "${TIMESTEPS:-100000}" --learning-rate 1e-4 --eval-freq 1000
}
lane_a() { run 4 awd; run 1 awd; run 1 fwd; run 2 fwd; run 3 rwd; run 4 fwd; }
lane_b() { run 3 fwd; run 2 awd; run 4 rwd; run 3 awd; run 2 rwd; run 1 rwd; }
run_lanes round5 "${1:-both}"
