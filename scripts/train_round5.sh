#!/usr/bin/env bash
# Fifth round (session 2): every cell continues from its own round-4 final checkpoint (transfer within the cell)
# with the learning rate lowered again (1e-4), an evaluation every 1000 steps, 100k steps, into
# runs/tyre<T>_<layout>_r5.
# Usage: [TIMESTEPS=100000] bash scripts/train_round5.sh [a|b|both]
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python}
run() {  # tyre layout
  local out="runs/tyre$1_$2_r5"
  if [ -f "$out/final/policy.pt" ]; then return; fi
  if [ -f "$out/checkpoints/model.zip" ]; then
    $PY train.py --tyre "$1" --layout "$2" --out "$out" --resume --no-progress
  else
    $PY train.py --tyre "$1" --layout "$2" --out "$out" --init-from "runs/tyre$1_$2_r4/checkpoints/model.zip" \
      --timesteps "${TIMESTEPS:-100000}" --learning-rate 1e-4 --eval-freq 1000 --no-progress
  fi
}
lane_a() { run 4 awd; run 1 awd; run 1 fwd; run 3 rwd; run 4 fwd; run 2 rwd; }
lane_b() { run 2 fwd; run 3 fwd; run 2 awd; run 4 rwd; run 3 awd; run 1 rwd; }
case "${1:-both}" in
  a) lane_a ;;
  b) lane_b ;;
  both) lane_a > runs/round5_a.log 2>&1 & lane_b > runs/round5_b.log 2>&1 & wait ;;
esac
