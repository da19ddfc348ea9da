#!/usr/bin/env bash
# The shipped default (6400 iterations: twin10000_long.sh, twin10000_continued.sh,
# twin10000_continued2.sh, then twin10000_continued3.sh) trained on for a fifth stage of 1600
# iterations (docs/RESULTS.md "A fifth stage").
#
# Written 2026-12-22 12:50 UTC, before this arm was trained. It was chosen after every earlier arm's
# validation and test figures, so its test figure is not a clean one.
#
# Why this arm: the fourth stage lowered the network-alone error on both splits as much as the third
# did (validation on 90 pairs 4.46 -> 3.64, test 2.52 -> 2.07), and ZoomOut with it (1.80 -> 1.75,
# 1.08 -> 0.88); its training loss was still falling (twin term, 100-iteration means, 829 -> 788;
# heat-kernel part, median, 96 -> 81). The arm repeats the fourth stage exactly but for the seed
# (5: new pairs and subsets): --init models/default (its weights, fresh Adam moments), 1600
# iterations at t = 0.001 throughout, lr 5e-4, every term and weight as the default was trained
# (7 blocks, batch-statistics BN, 1500 vertices, --orientation 1000, --fmap-orientation 100,
# --twin 10000 --twin-fractions 0.6,0.7,0.8, the same 150 shapes). The risks: the validation
# objective at t = 0.001 has been flat for two stages (so it no longer tells when to stop),
# zoomout-select's gains are small (2.006 -> 1.769 -> 1.707) and its test figure has not followed
# the network's (0.925, 0.932, 0.940).
#
# Ship rule (the same as the four stages before): the arm replaces the default only if, on the 90
# validation pairs (eval/faust_remeshed_person7_all_pairs.txt, --gt vts, 500 points a pair), it is
# better than the default as it ships both alone and with zoomout-select (the default's figures on
# the 90 pairs: twin10000_continued3/twin_w10000_continued6400.validation90.json, 3.64 alone and
# 1.707 with zoomout-select). The test pairs are run once after validation whatever its outcome and
# not used to choose.
# Outcome (2026-12-22 13:53 UTC; training 2416 s on a 2-core AMD EPYC of the Zen 3 generation,
# sharing it with a debug build and tests for most of the run; validation loss at t = 0.001
# 66.3 -> 65.5 -> 63.1 -> 64.5 -> 63.7 at iterations 0/500/1000/1500/1600): on the 90 pairs 3.41
# alone / 1.97 zoomout / 1.917 zoomout-select against the default's 3.64 / 1.75 / 1.707: better
# alone, worse with zoomout-select (ZoomOut failed on pairs with remeshed 073, 073 -> 077 1.91 ->
# 13.96), so the rule is not met and the default stays the 6400-iteration model. Test, once: 1.83
# (intra 1.42 / inter 2.23) / 0.884 / 0.939 (the default: 2.07 / 0.88 / 0.940). The weights were not
# committed (the script and seed make them again).
# Usage: eval/experiments/twin10000_continued4.sh OUT_DIR train|validation|test
#        (release build; CACHE=dir reuses preprocessed shapes and twins; INIT=dir the model to
#        continue, default models/default)
set -euo pipefail
out=${1:?output directory}; step=${2:?train, validation or test}
source "$(dirname "$0")/faust_sets.sh"
name=twin_w10000_continued8000
model="$out/$name"
methods=network,network-zoomout,network-zoomout-select
val90=eval/faust_remeshed_person7_all_pairs.txt
case $step in
  train)
    "$bin" train --data "${train_set[@]}" --validate "${val_set[@]}" --vertices 1500 \
      --batch-norm --lr 5e-4 --fmap-k 120 --checkpoint-every 0 --orientation 1000 \
      --fmap-orientation 100 --iterations 1600 --seed 5 --schedule 0:0.001 \
      --twin 10000 --twin-fractions 0.6,0.7,0.8 --init "${INIT:-models/default}" \
      "${cache[@]}" --out "$model" > "$out/$name.train.log" 2>&1 ;;
  validation)
    "$bin" eval --pairs "$val90" --gt vts --sample 500 --model "$model" --fmap-orientation 100 \
      --method "$methods" "${cache[@]}" > "$out/$name.validation90.json" 2> "$out/$name.validation90.log" ;;
  test) "$bin" eval --pairs eval/faust_registrations_test_pairs.txt --gt identity --sample 500 --model "$model" \
      --fmap-orientation 100 --method "$methods" "${cache[@]}" --plot "$out/$name.test.svg" > "$out/$name.test.json" 2> "$out/$name.test.log" ;;
esac
