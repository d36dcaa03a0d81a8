#!/usr/bin/env bash
# Fourth round (session 2): every cell restarts from the best final checkpoint on its surface (transfer), with a
# lower learning rate (3e-4) and an evaluation every 1000 steps (the kept policy is the best evaluated one), for
# 100k steps, into runs/tyre<T>_<layout>_r4.
# Usage: [TIMESTEPS=100000] bash scripts/train_round4.sh [a|b|both]
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/lanes.sh
run() {  # tyre layout source-run
  train_cell "runs/tyre$1_$2_r4" "$1" "$2" --init-from "runs/$3/checkpoints/model.zip" \
    --timesteps "${TIMESTEPS:-100000}" --learning-rate 3e-4 --eval-freq 1000
}
lane_a() { run 4 awd tyre4_rwd; run 1 awd tyre1_rwd_r3; run 1 fwd tyre1_rwd_r3; run 3 rwd tyre3_fwd;
           run 4 fwd tyre4_rwd; run 2 rwd tyre2_rwd; run 1 rwd tyre1_awd_r4; }
lane_b() { run 2 fwd tyre2_rwd; run 3 fwd tyre3_awd_r3; run 2 awd tyre2_rwd; run 4 rwd tyre4_rwd; run 3 awd tyre3_fwd; }
run_lanes round4 "${1:-both}"
