#!/usr/bin/env bash
# Trains every shipped checkpoint with issue 12's recipe, then copies them into models/.
#
# The recipe is scripts/train_two_stage.sh with 20 learned hypotheses, the heading / speed
# decoder frame and speed scaling, per fold 20 CPU-minutes of one thread for stage one (the
# no-interaction LSTM: the baseline column) and 15 for stage two (StarNet on the frozen LSTM).
# Two lanes of one thread each, so both cores are busy, into runs/recipe/; resumable: re-running
# continues each stage where it stopped. Checkpoints are selected on validation ADE only.
# Then each fold's nested leave-one-scene-out check (research/nested.py, `starnetd nested-check`):
# its stage two retrained without each place it trains on and scored there; a fold whose
# interaction does not hold on the places it never saw ships its stage two's epoch-0 candidate
# (exactly its LSTM). Then models/starnet-<set>.pt, models/lstm-<set>.pt and models/best.pt
# (StarNet trained on the train splits of all five sets), with their logs in
# models/training-logs/ (per-epoch loss, validation ADE / FDE and seconds; `starnetd report`
# tabulates them in the README) and the checks' results in results/nested/.
# Usage: scripts/train_all.sh          train both lanes, then ship
#        scripts/train_all.sh ship     only copy finished runs and checks into models/
set -uo pipefail
cd "$(dirname "$0")/.."
export HYPOTHESES=${HYPOTHESES:-20} HEADING=${HEADING:-1} SPEED=${SPEED:-1}
export LSTM_MINUTES=${LSTM_MINUTES:-20} STARNET_MINUTES=${STARNET_MINUTES:-15}
export OUT_DIR=${OUT_DIR:-runs/recipe}
sets=(eth hotel univ zara1 zara2)

nested="$OUT_DIR/nested"

check() {  # the nested check of each fold given, one thread, and the checkpoint it ships
  mkdir -p "$nested"
  for set in "$@"; do
    .venv/bin/starnetd --log-level info nested-check --fold "$set" --threads 1 \
      --model "$OUT_DIR/starnet-$set.pt" --lstm "$OUT_DIR/lstm-$set.pt" --out-dir "$nested" \
      --ship "$nested/starnet-$set.pt" >>"$nested/$set.log" 2>&1 || return 1
  done
}

ship() {
  local logs=models/training-logs
  mkdir -p "$logs" results/nested
  for set in "${sets[@]}" all; do
    cp "$nested/$set.json" results/nested/ || return 1
  done
  for set in "${sets[@]}"; do
    cp "$OUT_DIR/lstm-$set.pt" models/ && cp "$OUT_DIR/lstm-$set.log" "$logs/" || return 1
    cp "$nested/starnet-$set.pt" models/ && cp "$(log_of "$set")" "$logs/starnet-$set.log" || return 1
  done
  cp "$nested/starnet-all.pt" models/best.pt && cp "$(log_of all)" "$logs/best.log"
}

log_of() {  # the training log of what a fold ships: its epoch-0 candidate's, if the check wrote one
  if [ -f "$nested/starnet-$1.log" ]; then echo "$nested/starnet-$1.log"; else echo "$OUT_DIR/starnet-$1.log"; fi
}

if [ "${1:-}" != ship ]; then
  (scripts/train_two_stage.sh zara1 hotel univ && check zara1 hotel univ) & lane_a=$!
  (scripts/train_two_stage.sh eth zara2 all && check eth zara2 all) & lane_b=$!
  wait "$lane_a" || exit 1
  wait "$lane_b" || exit 1
fi
ship
