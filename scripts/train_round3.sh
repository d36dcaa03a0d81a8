#!/usr/bin/env bash
# Third round: the cells that stayed furthest from the optimum after rounds 1-2 start again from the best-trained
# neighbour cell (transfer), into runs/tyre<T>_<layout>_r3.
# Usage: [TIMESTEPS=60000] bash scripts/train_round3.sh [a|b|both]
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python}
run() {  # tyre layout source-run
  local out="runs/tyre$1_$2_r3"
  if [ -f "$out/final/policy.pt" ]; then return; fi
  if [ -f "$out/checkpoints/model.zip" ]; then
    $PY train.py --tyre "$1" --layout "$2" --out "$out" --resume --no-progress
  else
    $PY train.py --tyre "$1" --layout "$2" --out "$out" --init-from "runs/$3/checkpoints/model.zip" \
      --timesteps "${TIMESTEPS:-60000}" --no-progress
  fi
}
lane_a() { run 1 awd tyre1_fwd; run 1 rwd tyre2_rwd; }
lane_b() { run 4 awd tyre4_fwd; run 3 awd tyre3_fwd; }
case "${1:-both}" in
  a) lane_a ;;
  b) lane_b ;;
  both) lane_a > runs/round3_a.log 2>&1 & lane_b > runs/round3_b.log 2>&1 & wait ;;
esac
