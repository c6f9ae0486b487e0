#!/usr/bin/env bash
# Trains every shipped checkpoint: two lanes of one thread each, so both cores are busy.
# Each command is resumable (runs/<name>/last.pt): re-running this script after an interruption
# continues where it stopped. Logs go to models/training-logs/ (time per epoch is in them).
set -uo pipefail
cd "$(dirname "$0")/.."
starnetd=.venv/bin/starnetd
logs=models/training-logs
mkdir -p "$logs"
starnet_minutes=${STARNET_MINUTES:-30}
lstm_minutes=${LSTM_MINUTES:-16}

train() {  # name test-set minutes [extra flags]
  local name=$1 set=$2 minutes=$3; shift 3
  "$starnetd" --log-level info train --test-set "$set" --out "models/$name.pt" --threads 1 \
    --no-progress --max-minutes "$minutes" "$@" >>"$logs/$name.log" 2>&1
}

lane_a() {
  train starnet-univ univ "$starnet_minutes"
  train starnet-hotel hotel "$starnet_minutes"
  train lstm-eth eth "$lstm_minutes" --no-interaction
  train lstm-hotel hotel "$lstm_minutes" --no-interaction
}
lane_b() {
  train best all "$starnet_minutes"
  train starnet-zara2 zara2 "$starnet_minutes"
  train lstm-univ univ "$lstm_minutes" --no-interaction
  train lstm-zara1 zara1 "$lstm_minutes" --no-interaction
  train lstm-zara2 zara2 "$lstm_minutes" --no-interaction
}
case "${1:-all}" in
  a) lane_a ;;
  b) lane_b ;;
  all) lane_a & lane_b & wait ;;
esac
