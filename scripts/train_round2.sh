#!/usr/bin/env bash
# Second round: every cell continues from its first-round run (runs/tyre<T>_<layout>) in a new run folder
# (runs/tyre<T>_<layout>_r2) with a lower entropy target (-4 instead of -2: less action noise, closer to the limit).
# Usage: [TIMESTEPS=40000] bash scripts/train_round2.sh [a|b|both]
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python}
run() {  # tyre layout
  local src="runs/tyre$1_$2" out="runs/tyre$1_$2_r2"
  while [ ! -f "$src/final/policy.pt" ]; do sleep 20; done  # the first round of this cell must be done
  if [ -f "$out/final/policy.pt" ]; then return; fi
  if [ -f "$out/checkpoints/model.zip" ]; then
    $PY train.py --tyre "$1" --layout "$2" --out "$out" --resume --no-progress
  else
    $PY train.py --tyre "$1" --layout "$2" --out "$out" --init-from "$src/checkpoints/model.zip" \
      --timesteps "${TIMESTEPS:-40000}" --target-entropy -4 --no-progress
  fi
}
lane_a() { run 1 awd; run 1 fwd; run 1 rwd; run 2 awd; run 2 fwd; run 2 rwd; }
lane_b() { run 4 awd; run 4 fwd; run 4 rwd; run 3 awd; run 3 fwd; run 3 rwd; }
case "${1:-both}" in
  a) lane_a ;;
  b) lane_b ;;
  both) lane_a > runs/round2_a.log 2>&1 & lane_b > runs/round2_b.log 2>&1 & wait ;;
esac
