#!/usr/bin/env bash
# The shipped default (4800 iterations: twin10000_long.sh, twin10000_continued.sh, then
# twin10000_continued2.sh) trained on for a fourth stage of 1600 iterations (docs/RESULTS.md
# "A fourth stage").
#
# Written 2026-12-22 10:23 UTC, before this arm was trained. It was chosen after every earlier arm's
# validation and test figures, so its test figure is not a clean one.
#
# Why this arm: the third stage still lowered the network-alone error on both splits (validation on
# 90 pairs 5.03 -> 4.46, test 2.95 -> 2.52) and ZoomOut with it (2.21 -> 1.80, 1.49 -> 1.08), and its
# training loss was still falling (twin term, 100-iteration means, 890 -> 827; heat-kernel part,
# median, 94 -> 85). The arm repeats the third stage exactly but for the seed (4: new pairs and
# subsets): --init models/default (its weights, fresh Adam moments), 1600 iterations at t = 0.001
# throughout, lr 5e-4, every term and weight as the default was trained (7 blocks,
# batch-statistics BN, 1500 vertices, --orientation 1000, --fmap-orientation 100, --twin 10000
# --twin-fractions 0.6,0.7,0.8, the same 150 shapes). The risks: the gains shrink stage by stage
# (validation alone 5.84 -> 5.03 -> 4.46), the third stage's validation objective at t = 0.001 ended
# above its minimum (64.8 at 1500, 67.3 at 1600), and zoomout-select's test figure has not followed
# the network's (0.887, 0.925, 0.932).
#
# Ship rule (the same as the three stages before): the arm replaces the default only if, on the 90
# validation pairs (eval/faust_remeshed_person7_all_pairs.txt, --gt vts, 500 points a pair), it is
# better than the default as it ships both alone and with zoomout-select (the default's figures on
# the 90 pairs: twin10000_continued2/twin_w10000_continued4800.validation90.json, 4.46 alone and
# 1.769 with zoomout-select). The test pairs are run once after validation whatever its outcome and
# not used to choose.
# Outcome (2026-12-22 11:43 UTC; training 1596 s on a 2-core AMD EPYC of the Zen 3 generation,
# alone on it; validation loss at t = 0.001 69.0 -> 66.5 -> 68.8 -> 67.8 -> 69.5 at iterations
# 0/500/1000/1500/1600): on the 90 pairs 3.64 alone / 1.75 zoomout / 1.707 zoomout-select against
# the default's 4.46 / 1.80 / 1.769: better in both rule columns (and in the third), so it is the
# default now (models/default; the 4800-iteration model's weights stay in the history at c508414).
# Test, once: 2.07 (intra 1.62 / inter 2.53) / 0.88 / 0.940 (the default before 2.52 / 1.08 /
# 0.932).
# Usage: eval/experiments/twin10000_continued2.sh OUT_DIR train|validation|test
#        (release build; CACHE=dir reuses preprocessed shapes and twins; INIT=dir the model to
#        continue, default models/default)
set -euo pipefail
out=${1:?output directory}; step=${2:?train, validation or test}
source "$(dirname "$0")/faust_sets.sh"
name=twin_w10000_continued6400
model="$out/$name"
methods=network,network-zoomout,network-zoomout-select
val90=eval/faust_remeshed_person7_all_pairs.txt
case $step in
  train)
    "$bin" train --data "${train_set[@]}" --validate "${val_set[@]}" --vertices 1500 \
      --batch-norm --lr 5e-4 --fmap-k 120 --checkpoint-every 0 --orientation 1000 \
      --fmap-orientation 100 --iterations 1600 --seed 4 --schedule 0:0.001 \
      --twin 10000 --twin-fractions 0.6,0.7,0.8 --init "${INIT:-models/default}" \
      "${cache[@]}" --out "$model" > "$out/$name.train.log" 2>&1 ;;
  validation)
    "$bin" eval --pairs "$val90" --gt vts --sample 500 --model "$model" --fmap-orientation 100 \
      --method "$methods" "${cache[@]}" > "$out/$name.validation90.json" 2> "$out/$name.validation90.log" ;;
  test) "$bin" eval --pairs eval/faust_registrations_test_pairs.txt --gt identity --sample 500 --model "$model" \
      --fmap-orientation 100 --method "$methods" "${cache[@]}" --plot "$out/$name.test.svg" > "$out/$name.test.json" 2> "$out/$name.test.log" ;;
esac
