#!/usr/bin/env bash
# Train the 12 SAC drivers in two lanes of transfer chains (each cell starts from a neighbouring cell's weights;
# the two first cells start from scratch). Each command can be re-run after an interruption (it resumes).
# Usage: bash scripts/train_all.sh [a|b|both]   (default both, in parallel)
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/lanes.sh
run() {  # tyre layout [source-run]
  if [ -n "${3:-}" ]; then
    train_cell "runs/tyre$1_$2" "$1" "$2" --init-from "runs/$3/checkpoints/model.zip"
  else
    train_cell "runs/tyre$1_$2" "$1" "$2"
  fi
}
lane_a() { run 1 awd; run 1 fwd tyre1_awd; run 1 rwd tyre1_awd; run 2 awd tyre1_awd; run 2 fwd tyre2_awd; run 2 rwd tyre2_awd; }
lane_b() { run 4 awd; run 4 fwd tyre4_awd; run 4 rwd tyre4_awd; run 3 awd tyre4_awd; run 3 fwd tyre3_awd; run 3 rwd tyre3_awd; }
run_lanes lane "${1:-both}"
