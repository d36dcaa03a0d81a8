#!/usr/bin/env bash
# Sixth round (session 2, end): the cells furthest from the optimum continue once more at a lower learning rate
# (gravel AWD/FWD and dirt RWD from round 5 at 5e-5; dry RWD, not run in round 5, from round 4 at 1e-4),
# 60k steps, an evaluation every 1000 steps, into runs/tyre<T>_<layout>_r6.
# Usage: [TIMESTEPS=60000] bash scripts/train_round6.sh [a|b|both]
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/lanes.sh
run() {  # tyre layout source-run learning-rate
  train_cell "runs/tyre$1_$2_r6" "$1" "$2" --init-from "runs/$3/checkpoints/model.zip" \
    --timesteps "${TIMESTEPS:-60000}" --learning-rate "$4" --eval-freq 1000
}
lane_a() { run 4 awd tyre4_awd_r5 5e-5; run 3 rwd tyre3_rwd_r5 5e-5; }
lane_b() { run 4 fwd tyre4_fwd_r5 5e-5; run 1 rwd tyre1_rwd_r4 1e-4; }
run_lanes round6 "${1:-both}"
