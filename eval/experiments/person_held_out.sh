#!/usr/bin/env bash
# The shipped default's training chain again with person 7 held out (issue 34: a validation split of
# people the model has not seen; docs/RESULTS.md "Training through the solve: the default model").
#
# Written 2026-12-25, before any stage below was trained.
#
# The default's validation pairs (remeshed person 7) are poses of a person whose registrations it
# was trained on, so its validation figures may be optimistic. This replays its four stages exactly
# (twin10000_long.sh, then twin10000_continued.sh, continued2 and continued3: 4 x 1600 iterations,
# each from the weights before) on train_set_without_7 (people 0-6, 140 shapes; faust_sets.sh), and
# validates each stage on the same 90 pairs (eval/faust_remeshed_person7_all_pairs.txt, --gt vts,
# 500 points a pair). It measures; it chooses nothing. What it answers: by how much the held-in
# validation figures of the shipped chain (alone / zoomout / zoomout-select: stage 1 5.84 / 2.85 /
# 2.100, stage 4 3.64 / 1.75 / 1.707) are lower than a held-out person's, and whether the stages'
# order of merit stays the same; from then on, choices are made on these models' validation. The test
# pairs are not run by this script.
# Cost: each stage took 1596-3590 s of training on a 2-core machine (the default's records).
# Outcome, stage 1 (2026-12-25 14:30 UTC; training 962 s): on the 90 pairs 5.95 alone / 1.96
# zoomout / 2.003 zoomout-select against the held-in stage 1's 5.84 / 2.85 / 2.100. Stages 2-4: not
# run yet. Each starts from the stage before; the weights are not kept in the repository (its
# card.json and training.json are), so stage 1 is trained again first: training is deterministic for
# its seed, and its weights must come out with the card's weights_sha256 (00b1652b...).
# Usage: eval/experiments/person_held_out.sh OUT_DIR train|validation STAGE   (STAGE 1-4; release
#        build; CACHE=dir reuses preprocessed shapes and twins)
set -euo pipefail
out=${1:?output directory}; step=${2:?train or validation}; stage=${3:?stage 1-4}
source "$(dirname "$0")/faust_sets.sh"
name=held_out_7_stage$stage
model="$out/$name"
methods=network,network-zoomout,network-zoomout-select
val90=eval/faust_remeshed_person7_all_pairs.txt
case $stage in
  1) recipe=(--lr 1e-3 --seed 1 --schedule 0:0.01,800:0.001) ;;
  2|3|4) recipe=(--lr 5e-4 --seed "$stage" --schedule 0:0.001 --init "$out/held_out_7_stage$((stage - 1))") ;;
  *) echo "stage 1-4" >&2; exit 2 ;;
esac
case $step in
  train)
    "$bin" train --data "${train_set_without_7[@]}" --validate "${val_set[@]}" --vertices 1500 \
      --batch-norm --fmap-k 120 --checkpoint-every 0 --orientation 1000 --fmap-orientation 100 \
      --iterations 1600 "${recipe[@]}" --twin 10000 --twin-fractions 0.6,0.7,0.8 \
      "${cache[@]}" --out "$model" > "$out/$name.train.log" 2>&1 ;;
  validation)
    "$bin" eval --pairs "$val90" --gt vts --sample 500 --model "$model" --fmap-orientation 100 \
      --method "$methods" "${cache[@]}" > "$out/$name.validation90.json" 2> "$out/$name.validation90.log" ;;
  *) echo "train or validation" >&2; exit 2 ;;
esac
