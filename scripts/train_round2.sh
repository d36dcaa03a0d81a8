#!/usr/bin/env bash
# Second round: every cell continues from its first-round run (runs/tyre<T>_<layout>) in a new run folder
# (runs/tyre<T>_<layout>_r2) with a lower entropy target (-4 instead of -2: less action noise, closer to the limit).
# Usage: [TIMESTEPS=40000] bash scripts/train_round2.sh [a|b|both]
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/lanes.sh
run() {  # tyre layout
  local src="runs/tyre$1_$2"
  while [ ! -f "$src/final/policy.pt" ]; do sleep 20; done  # the first round of this cell must be done
  train_cell "runs/tyre$1_$2_r2" "$1" "$2" --init-from "$src/checkpoints/model.zip" \
    --timesteps "${TIMESTEPS:-40000}" --target-entropy -4
}
lane_a() { run 1 awd; run 1 fwd; run 1 rwd; run 2 awd; run 2 fwd; run 2 rwd; }
lane_b() { run 4 awd; run 4 fwd; run 4 rwd; run 3 awd; run 3 fwd; run 3 rwd; }
run_lanes round2 "${1:-both}"
