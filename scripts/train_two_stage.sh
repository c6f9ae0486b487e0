#!/usr/bin/env bash
# Issue 12's recipe, per leave-one-out fold, at most 60 CPU-minutes of one core:
#   stage one, the no-interaction LSTM (the baseline column), lr halved every 8 epochs;
#   stage two, the per-agent StarNet started from that LSTM with its host frozen: only the hub
#   and the fading interaction are trained (with dilation augmentation), and the LSTM itself is
#   the epoch-0 candidate, so on validation stage two never ends worse than stage one, and a
#   person far from everyone is predicted by exactly the LSTM.
# Usage: scripts/train_two_stage.sh SET [SET ...]   (one lane, one thread; run two for 2 cores)
# Resumable: re-running the same command continues each stage where it stopped (runs/<name>/).
# Checkpoints go to $OUT_DIR (default runs/two-stage; copy them to models/ once all five are
# done), logs beside them. Checkpoints are selected on validation ADE only.
set -uo pipefail
cd "$(dirname "$0")/.."
starnetd=.venv/bin/starnetd
out_dir=${OUT_DIR:-runs/two-stage}
lstm_minutes=${LSTM_MINUTES:-25}
starnet_minutes=${STARNET_MINUTES:-35}
# HYPOTHESES=K: both stages predict K learned hypotheses with weights (ModelConfig.hypotheses)
hypotheses=${HYPOTHESES:-0}
model_flags=()
[ "$hypotheses" -gt 0 ] && model_flags=(--model-config "hypotheses=$hypotheses" --samples "$hypotheses")
# HEADING=1: both stages decode in the heading / speed frame (ModelConfig.decoder_frame);
# SPEED=1: both stages train with speed-scaling augmentation (scale_prob 0.5, scale_max 1.6)
[ "${HEADING:-0}" = 1 ] && model_flags+=(--model-config decoder_frame=heading)
[ "${SPEED:-0}" = 1 ] && model_flags+=(--train-config scale_prob=0.5 --train-config scale_max=1.6)
# AGENT_FEATURE=local: stage two's interaction reads the neighbours within 3 m (ModelConfig.
# agent_feature "local") in place of the crowd-wide bump feature
agent_feature=${AGENT_FEATURE:-bump}
mkdir -p "$out_dir"

stage() {  # name test-set minutes [train flags]
  local name=$1 set=$2 minutes=$3; shift 3
  "$starnetd" --log-level info train --test-set "$set" --out "$out_dir/$name.pt" \
    --run-dir "$out_dir/$name" --threads 1 --no-progress --max-minutes "$minutes" \
    "${model_flags[@]}" "$@" >>"$out_dir/$name.log" 2>&1
}

for set in "$@"; do
  stage "lstm-$set" "$set" "$lstm_minutes" --no-interaction --max-epochs 40 --patience 8 \
    --train-config lr_decay_every=8 || exit 1
  stage "starnet-$set" "$set" "$starnet_minutes" --max-epochs 20 --patience 6 \
    --model-config host_frame=agent --model-config hub_input=bump \
    --model-config "agent_feature=$agent_feature" \
    --train-config "init_from=$out_dir/lstm-$set.pt" --train-config freeze_init=true \
    --train-config dilate_prob=0.5 --train-config dilate_max=8 \
    --train-config lr_decay_every=4 || exit 1
done
