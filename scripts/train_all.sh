#!/usr/bin/env bash
# Train the 12 SAC drivers in two lanes of transfer chains (each cell starts from a neighbouring cell's weights;
# the two first cells start from scratch). Each command can be re-run with --resume after an interruption.
# Usage: bash scripts/train_all.sh [lane]   (lane a, b or both; default both, in parallel)
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python}
run() {  # tyre layout [source-run]
  local out="runs/tyre$1_$2"
  if [ -f "$out/final/policy.pt" ]; then return; fi
  local init=()
  [ -n "${3:-}" ] && init=(--init-from "runs/$3/checkpoints/model.zip")
  if [ -f "$out/checkpoints/model.zip" ]; then
    $PY train.py --tyre "$1" --layout "$2" --out "$out" --resume --no-progress
  else
    $PY train.py --tyre "$1" --layout "$2" --out "$out" "${init[@]}" --no-progress
  fi
}
lane_a() { run 1 awd; run 1 fwd tyre1_awd; run 1 rwd tyre1_awd; run 2 awd tyre1_awd; run 2 fwd tyre2_awd; run 2 rwd tyre2_awd; }
lane_b() { run 4 awd; run 4 fwd tyre4_awd; run 4 rwd tyre4_awd; run 3 awd tyre4_awd; run 3 fwd tyre3_awd; run 3 rwd tyre3_awd; }
case "${1:-both}" in
  a) lane_a ;;
  b) lane_b ;;
  both) lane_a > runs/lane_a.log 2>&1 & lane_b > runs/lane_b.log 2>&1 & wait ;;
esac
