#!/usr/bin/env bash
# Third round: the cells that stayed furthest from the optimum after rounds 1-2 start again from the best-trained
# neighbour cell (transfer), into runs/tyre<T>_<layout>_r3.
# Usage: [TIMESTEPS=60000] bash scripts/train_round3.sh [a|b|both]
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/lanes.sh
run() {  # tyre layout source-run
  train_cell "runs/tyre$1_$2_r3" "$1" "$2" --init-from "runs/$3/checkpoints/model.zip" \
    --timesteps "${TIMESTEPS:-60000}"
}
lane_a() { run 1 awd tyre1_fwd; run 1 rwd tyre2_rwd; }
lane_b() { run 4 awd tyre4_fwd; run 3 awd tyre3_fwd; }
run_lanes round3 "${1:-both}"
