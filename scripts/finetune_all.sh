#!/usr/bin/env bash
# ES fine-tuning (agents.finetune) of the 12 shipped SAC drivers into runs/es_tyre<T>_<layout>, two lanes; resumable:
# a cell whose run exists is resumed (up to ITERATIONS), so re-running the script after a kill continues it.
# Usage: [ITERATIONS=1800] bash scripts/finetune_all.sh [a|b|both]; then python -m agents.export --pick runs/es_*/
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/lanes.sh
# one BLAS/OpenMP thread per process: two processes on two cores, each doing small matrix products
export OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 MKL_NUM_THREADS=1
es_cell() {  # tyre layout
  local out="runs/es_tyre$1_$2"
  if [ -f "$out/es_state.npz" ]; then
    $PY -u -m agents.finetune --tyre "$1" --layout "$2" --out "$out" --iterations "${ITERATIONS:-1800}" --resume
  else
    $PY -u -m agents.finetune --tyre "$1" --layout "$2" --out "$out" --iterations "${ITERATIONS:-1800}"
  fi
}
lane_a() { es_cell 1 awd; es_cell 1 rwd; es_cell 2 fwd; es_cell 3 awd; es_cell 3 rwd; es_cell 4 fwd; }
lane_b() { es_cell 4 awd; es_cell 1 fwd; es_cell 2 awd; es_cell 2 rwd; es_cell 3 fwd; es_cell 4 rwd; }
run_lanes finetune "${1:-both}"
