#!/usr/bin/env bash
# Issue 12's ablation: each change alone and together, on two folds (zara1, eth), the same CPU
# budget for every row ($MINUTES CPU-minutes of one thread per row and fold, default 40).
# Checkpoints go to models/ablation/<row>-<set>.pt; `starnetd report` evaluates every one it
# finds (EVALUATION.md, "Ablation"), with i.i.d. and quasi-random noise, but a row whose run
# dir here says it trains on (its checkpoint is the best epoch so far). Resumable: re-run the
# same command (runs/ablation/<row>-<set>/). Selected on validation ADE only.
# Usage: scripts/ablate_issue12.sh [SET ...]   (default: zara1 eth; one lane, one thread)
# ROWS="stage1 stage1-hypotheses" trains only those rows (in the order below); a twostage row
# starts from its stage-one row's checkpoint, which must then exist.
set -uo pipefail
cd "$(dirname "$0")/.."
starnetd=.venv/bin/starnetd
minutes=${MINUTES:-40}
out=models/ablation
mkdir -p "$out" runs/ablation

train() {  # row set minutes [train flags]
  local row=$1 set=$2 budget=$3; shift 3
  if [[ -n "${ROWS:-}" && " $ROWS " != *" $row "* ]]; then return 0; fi
  "$starnetd" --log-level info train --test-set "$set" --out "$out/$row-$set.pt" \
    --run-dir "runs/ablation/$row-$set" --threads 1 --no-progress --max-minutes "$budget" \
    --max-epochs 200 --patience 8 "$@" >>"runs/ablation/$row-$set.log" 2>&1
}
peragent=(--model-config host_frame=agent --model-config hub_input=bump
          --model-config agent_feature=bump)
dilation=(--train-config dilate_prob=0.5 --train-config dilate_max=8)
speed=(--train-config scale_prob=0.5 --train-config scale_max=1.6)
schedule=(--train-config lr_decay_every=8)
# a two-stage row splits its budget as the recipe does: 25 of every 60 minutes, then 35
stage_one=$(( minutes * 25 / 60 )) stage_two=$(( minutes - minutes * 25 / 60 ))

for set in "${@:-zara1 eth}"; do
  for s in $set; do
    # the no-interaction LSTM: constant lr, the schedule, the schedule + speed scaling
    train lstm "$s" "$minutes" --no-interaction || exit 1
    train lstm-schedule "$s" "$minutes" --no-interaction "${schedule[@]}" || exit 1
    train lstm-schedule-speed "$s" "$minutes" --no-interaction "${schedule[@]}" "${speed[@]}" \
      || exit 1
    # StarNet per-agent, trained in one stage (all weights at once), with dilation
    train starnet-onestage "$s" "$minutes" "${peragent[@]}" "${schedule[@]}" "${dilation[@]}" \
      || exit 1
    # the recipe: the LSTM, then the interaction on its frozen host; without dilation; with
    # speed scaling in both stages
    train stage1 "$s" "$stage_one" --no-interaction "${schedule[@]}" || exit 1
    train twostage "$s" "$stage_two" "${peragent[@]}" --train-config lr_decay_every=4 \
      --train-config "init_from=$out/stage1-$s.pt" --train-config freeze_init=true \
      "${dilation[@]}" || exit 1
    train twostage-nodilation "$s" "$stage_two" "${peragent[@]}" --train-config lr_decay_every=4 \
      --train-config "init_from=$out/stage1-$s.pt" --train-config freeze_init=true || exit 1
    train stage1-speed "$s" "$stage_one" --no-interaction "${schedule[@]}" "${speed[@]}" || exit 1
    train twostage-speed "$s" "$stage_two" "${peragent[@]}" --train-config lr_decay_every=4 \
      --train-config "init_from=$out/stage1-speed-$s.pt" --train-config freeze_init=true \
      "${dilation[@]}" "${speed[@]}" || exit 1
    # the recipe with 20 learned hypotheses (winner-takes-all) in place of latent noise
    hyp=(--model-config hypotheses=20)
    train stage1-hypotheses "$s" "$stage_one" --no-interaction "${schedule[@]}" "${hyp[@]}" \
      || exit 1
    train twostage-hypotheses "$s" "$stage_two" "${peragent[@]}" "${hyp[@]}" \
      --train-config lr_decay_every=4 --train-config "init_from=$out/stage1-hypotheses-$s.pt" \
      --train-config freeze_init=true "${dilation[@]}" || exit 1
    # and with the heading / speed decoder frame (eth's case: ModelConfig.decoder_frame)
    heading=(--model-config decoder_frame=heading)
    train stage1-hypotheses-heading "$s" "$stage_one" --no-interaction "${schedule[@]}" \
      "${hyp[@]}" "${heading[@]}" || exit 1
    train stage1-hypotheses-heading-speed "$s" "$stage_one" --no-interaction "${schedule[@]}" \
      "${hyp[@]}" "${heading[@]}" "${speed[@]}" || exit 1
    # the shipped recipe at the same total budget: its interaction on the frozen stage one
    # above (stage two), against the same no-interaction model given the whole budget
    recipe=("${hyp[@]}" "${heading[@]}" "${speed[@]}")
    train twostage-hypotheses-heading-speed "$s" "$stage_two" "${peragent[@]}" "${recipe[@]}" \
      --train-config lr_decay_every=4 --train-config freeze_init=true \
      --train-config "init_from=$out/stage1-hypotheses-heading-speed-$s.pt" \
      "${dilation[@]}" || exit 1
    train lstm-hypotheses-heading-speed "$s" "$minutes" --no-interaction "${schedule[@]}" \
      "${recipe[@]}" || exit 1
    # the same stage two trained jointly: the host (stage one's weights) learns beside the
    # interaction, at half the learning rate (it starts trained), so the hub is not capped by
    # a host that was fitted without it
    train twostage-joint-hypotheses-heading-speed "$s" "$stage_two" "${peragent[@]}" \
      "${recipe[@]}" --train-config lr=5e-4 --train-config lr_decay_every=4 \
      --train-config "init_from=$out/stage1-hypotheses-heading-speed-$s.pt" "${dilation[@]}" \
      || exit 1
    # the recipe's stage two with the local neighbour feature in place of bump's
    # crowd extremes (ModelConfig.agent_feature "local": neighbours within 3 m only)
    train twostage-local-hypotheses-heading-speed "$s" "$stage_two" \
      --model-config host_frame=agent --model-config hub_input=bump \
      --model-config agent_feature=local "${recipe[@]}" --train-config lr_decay_every=4 \
      --train-config freeze_init=true \
      --train-config "init_from=$out/stage1-hypotheses-heading-speed-$s.pt" \
      "${dilation[@]}" || exit 1
  done
done
