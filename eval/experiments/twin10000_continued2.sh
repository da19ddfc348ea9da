#!/usr/bin/env bash
# The shipped default (3200 iterations: twin10000_long.sh, then twin10000_continued.sh) trained on
# for a third stage of 1600 iterations (docs/RESULTS.md "A third stage").
#
# Written 2026-12-22 08:14 UTC, before this arm was trained. It was chosen after every earlier arm's
# validation and test figures, so its test figure is not a clean one.
#
# Why this arm: the second stage's training loss had not levelled off when it stopped (its twin term,
# averaged over 100 iterations, 984 over its first hundred and 865 over its last), and each doubling
# of iterations so far lowered the network-alone error on both splits (validation on 90 pairs 5.84 ->
# 5.03, test 3.55 -> 2.95, the second stage). The goal of 3 alone is met by 0.05 on a test figure
# that is not clean, so a margin is worth an arm. The arm repeats the second stage exactly but for
# the seed (3: new pairs and subsets): --init models/default (its weights, fresh Adam moments), 1600
# iterations at t = 0.001 throughout, lr 5e-4, every term and weight as the default was trained (7
# blocks, batch-statistics BN, 1500 vertices, --orientation 1000, --fmap-orientation 100, --twin
# 10000 --twin-fractions 0.6,0.7,0.8, the same 150 shapes). The risks: the second stage's validation
# loss at t = 0.001 did not fall monotonically (75.9 -> 71.6 -> 74.6 -> 72.5), and with it
# zoomout-select moved the other way from the network on the test pairs (0.887 -> 0.925).
#
# Ship rule (the same as twin10000_long.sh and twin10000_continued.sh): the arm replaces the default
# only if, on the 90 validation pairs (eval/faust_remeshed_person7_all_pairs.txt, --gt vts, 500
# points a pair), it is better than the default as it ships both alone and with zoomout-select (the
# default's figures on the 90 pairs: twin10000_continued/twin_w10000_continued3200.validation90.json,
# 5.03 alone and 2.006 with zoomout-select). The test pairs are run once after validation whatever
# its outcome and not used to choose.
# Outcome (2026-12-22 09:38 UTC; training 2340 s on a 2-core AMD EPYC of the Zen 3 generation, shared
# with a build and tests for its first 400 iterations; validation loss at t = 0.001 67.4 -> 69.7 ->
# 66.4 -> 64.8 -> 67.3 at iterations 0/500/1000/1500/1600): on the 90 pairs 4.46 alone / 1.80
# zoomout / 1.769 zoomout-select against the default's 5.03 / 2.21 / 2.006: better in both rule
# columns (and in the third), so it is the default now (models/default; the 3200-iteration
# model's weights stay in the history at bfc5a8b). Test, once: 2.52 (intra 2.03 / inter 3.02) /
# 1.08 / 0.932 (the default before 2.95 / 1.49 / 0.925).
# Usage: eval/experiments/twin10000_continued2.sh OUT_DIR train|validation|test
#        (release build; CACHE=dir reuses preprocessed shapes and twins; INIT=dir the model to
#        continue, default models/default)
set -euo pipefail
out=${1:?output directory}; step=${2:?train, validation or test}
source "$(dirname "$0")/faust_sets.sh"
name=twin_w10000_continued4800
model="$out/$name"
methods=network,network-zoomout,network-zoomout-select
val90=eval/faust_remeshed_person7_all_pairs.txt
case $step in
  train)
    "$bin" train --data "${train_set[@]}" --validate "${val_set[@]}" --vertices 1500 \
      --batch-norm --lr 5e-4 --fmap-k 120 --checkpoint-every 0 --orientation 1000 \
      --fmap-orientation 100 --iterations 1600 --seed 3 --schedule 0:0.001 \
      --twin 10000 --twin-fractions 0.6,0.7,0.8 --init "${INIT:-models/default}" \
      "${cache[@]}" --out "$model" > "$out/$name.train.log" 2>&1 ;;
  validation)
    "$bin" eval --pairs "$val90" --gt vts --sample 500 --model "$model" --fmap-orientation 100 \
      --method "$methods" "${cache[@]}" > "$out/$name.validation90.json" 2> "$out/$name.validation90.log" ;;
  test) "$bin" eval --pairs eval/faust_registrations_test_pairs.txt --gt identity --sample 500 --model "$model" \
      --fmap-orientation 100 --method "$methods" "${cache[@]}" --plot "$out/$name.test.svg" > "$out/$name.test.json" 2> "$out/$name.test.log" ;;
esac
