# Shared by the scripts/train_*.sh rounds (sourced, not run): one resumable training run per cell, two lanes.
PY=${PYTHON:-python}

# train_cell OUT TYRE LAYOUT [train.py flags of a fresh start...]: skips a finished run, resumes an interrupted one
# (its settings are in its config.json), else starts it with the given flags.
train_cell() {
  local out=$1 tyre=$2 layout=$3
  shift 3
  if [ -f "$out/final/policy.pt" ]; then return; fi
  if [ -f "$out/checkpoints/model.zip" ]; then
    $PY train.py --tyre "$tyre" --layout "$layout" --out "$out" --resume --no-progress
  else
    $PY train.py --tyre "$tyre" --layout "$layout" --out "$out" --no-progress "$@"
  fi
}

# run_lanes NAME [a|b|both]: the round's lane_a and lane_b, one of them or both in parallel (logs in
# runs/NAME_a.log and runs/NAME_b.log).
run_lanes() {
  case "${2:-both}" in
    a) lane_a ;;
    b) lane_b ;;
    both) mkdir -p runs; lane_a > "runs/$1_a.log" 2>&1 & lane_b > "runs/$1_b.log" 2>&1 & wait ;;
    *) echo "usage: $0 [a|b|both]" >&2; return 2 ;;
  esac
}
