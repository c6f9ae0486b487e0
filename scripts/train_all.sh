#!/usr/bin/env bash
# Trains every shipped checkpoint with issue 12's recipe, then copies them into models/.
#
# The recipe is scripts/train_two_stage.sh with 20 learned hypotheses, the heading / speed
# decoder frame and speed scaling, per fold 20 CPU-minutes of one thread for stage one (the
# no-interaction LSTM: the baseline column) and 15 for stage two (StarNet on the frozen LSTM).
# Two lanes of one thread each, so both cores are busy, into runs/recipe/; resumable: re-running
# continues each stage where it stopped. Checkpoints are selected on validation ADE only.
# Then models/starnet-<set>.pt, models/lstm-<set>.pt and models/best.pt (StarNet trained on the
# train splits of all five sets), with their logs in models/training-logs/ (per-epoch loss,
# validation ADE / FDE and seconds; `starnetd report` tabulates them in the README).
# Usage: scripts/train_all.sh          train both lanes, then ship
#        scripts/train_all.sh ship     only copy finished runs into models/
set -uo pipefail
cd "$(dirname "$0")/.."
export HYPOTHESES=${HYPOTHESES:-20} HEADING=${HEADING:-1} SPEED=${SPEED:-1}
export LSTM_MINUTES=${LSTM_MINUTES:-20} STARNET_MINUTES=${STARNET_MINUTES:-15}
export OUT_DIR=${OUT_DIR:-runs/recipe}
sets=(eth hotel univ zara1 zara2)

ship() {
  local logs=models/training-logs
  mkdir -p "$logs"
  for set in "${sets[@]}"; do
    for kind in lstm starnet; do
      cp "$OUT_DIR/$kind-$set.pt" models/ && cp "$OUT_DIR/$kind-$set.log" "$logs/" || return 1
    done
  done
  cp "$OUT_DIR/starnet-all.pt" models/best.pt && cp "$OUT_DIR/starnet-all.log" "$logs/best.log"
}

if [ "${1:-}" != ship ]; then
  scripts/train_two_stage.sh zara1 hotel univ & lane_a=$!
  scripts/train_two_stage.sh eth zara2 all & lane_b=$!
  wait "$lane_a" || exit 1
  wait "$lane_b" || exit 1
fi
ship
