#!/usr/bin/env bash
# Issue 12's experiment: the recipe's stage two (scripts/train_two_stage.sh, as
# scripts/train_all.sh runs it: 15 CPU-minutes of one thread, 20 learned hypotheses, the
# heading / speed frame, speed scaling, dilation) with agent_feature "local" (neighbours within
# 3 m) in place of "bump", started from the shipped stage one, models/lstm-<set>.pt, frozen.
# Its epoch-by-epoch validation ADE / FDE (runs/local/starnet-local-<set>.log) against the
# shipped StarNet's (models/training-logs/starnet-<set>.log) is the comparison; not shipped.
# Usage: scripts/train_local_feature.sh SET [SET ...]   (one lane, one thread; resumable)
set -uo pipefail
cd "$(dirname "$0")/.."
out=runs/local
mkdir -p "$out"
for set in "$@"; do
  .venv/bin/starnetd --log-level info train --test-set "$set" --out "$out/starnet-local-$set.pt" \
    --run-dir "$out/starnet-local-$set" --threads 1 --no-progress --max-minutes 15 \
    --max-epochs 20 --patience 6 --samples 20 --model-config hypotheses=20 \
    --model-config decoder_frame=heading --model-config host_frame=agent \
    --model-config hub_input=bump --model-config agent_feature=local \
    --train-config scale_prob=0.5 --train-config scale_max=1.6 \
    --train-config dilate_prob=0.5 --train-config dilate_max=8 \
    --train-config lr_decay_every=4 --train-config freeze_init=true \
    --train-config "init_from=models/lstm-$set.pt" >>"$out/starnet-local-$set.log" 2>&1 || exit 1
done
