#!/usr/bin/env bash
# The twin term at W = 10000 for 1600 iterations, judged on all 90 validation pairs (docs/RESULTS.md "The
# twin term at W = 10000").
#
# Written 2026-12-22 00:10 UTC, before this arm was trained. It was chosen after every twin arm's
# validation and test figures (twin_term.sh, twin_long.sh, twin3000_long.sh), so its test figure
# is not a clean one.
#
# Why this arm: at 1600 iterations raising the twin weight from W = 1000 to W = 3000 lowered the
# network alone on both splits (90 validation pairs 7.13 -> 6.15, test 3.94 -> 3.53), and at 800
# iterations the network alone fell monotonically over W = 0 / 100 / 1000 / 3000. The network-alone
# goal (<= 3) is the one left, so the arm is the shipped default's run with only the weight
# changed: W = 10000, 1600 iterations, t = 0.01 for 0-799 and 0.001 from 800; everything else as
# twin3000_long.sh (7 blocks, batch-statistics BN, seed 1, Adam 1e-3, 1500 vertices,
# --orientation 1000, --fmap-orientation 100, SHOT input, the default's 150 shapes).
# The risk: the heat fit gives way to the twin term (validation heat loss at t = 0.01 ended at
# 12.19 for W = 3000 against 9.70 for W = 1000), and zoomout-select may lose what the network gains.
#
# Ship rule: the arm replaces the default only if, on the 90 validation pairs
# (eval/faust_remeshed_person7_all_pairs.txt, --gt vts, 500 points a pair), it is better than the
# default as it ships both alone and with zoomout-select (the default's figures on the 90 pairs:
# twin3000_long/twin_w3000_long1600.validation90.json, 6.15 alone and 2.116 with zoomout-select).
# The test pairs are run once after validation whatever its outcome and not used to choose.
#
# Outcome (2026-12-22 01:52 UTC; training 3590 s on a 2-core AMD EPYC of the Zen 4 generation,
# builds and tests sharing the machine for part of it; validation loss 40.8 -> 17.1 -> 18.8 ->
# 20.7 at iterations 0/500/1000/1600): on the 90 pairs 5.84 alone / 2.85 zoomout / 2.100
# zoomout-select against the default's 6.15 / 2.45 / 2.116: better in both rule columns, so it is
# the default now (models/default; the W = 3000 model's weights stay in the history at afebcd8).
# Test, once: 3.55 (intra 2.90 / inter 4.19) / 1.66 / 0.887 (the W = 3000 default 3.53 / 1.32 /
# 0.988).
# Usage: eval/experiments/twin10000_long.sh OUT_DIR train|validation|test
#        (release build; CACHE=dir reuses preprocessed shapes and twins)
set -euo pipefail
out=${1:?output directory}; step=${2:?train, validation or test}
source "$(dirname "$0")/faust_sets.sh"
name=twin_w10000_long1600
model="$out/$name"
methods=network,network-zoomout,network-zoomout-select
val90=eval/faust_remeshed_person7_all_pairs.txt
case $step in
  train)
    "$bin" train --data "${train_set[@]}" --validate "${val_set[@]}" --vertices 1500 \
      --batch-norm --lr 1e-3 --fmap-k 120 --checkpoint-every 0 --orientation 1000 \
      --fmap-orientation 100 --iterations 1600 --seed 1 --schedule 0:0.01,800:0.001 \
      --twin 10000 --twin-fractions 0.6,0.7,0.8 \
      "${cache[@]}" --out "$model" > "$out/$name.train.log" 2>&1 ;;
  validation)
    "$bin" eval --pairs "$val90" --gt vts --sample 500 --model "$model" --fmap-orientation 100 \
      --method "$methods" "${cache[@]}" > "$out/$name.validation90.json" 2> "$out/$name.validation90.log" ;;
  test) "$bin" eval --pairs eval/faust_registrations_test_pairs.txt --gt identity --sample 500 --model "$model" \
      --fmap-orientation 100 --method "$methods" "${cache[@]}" --plot "$out/$name.test.svg" > "$out/$name.test.json" 2> "$out/$name.test.log" ;;
esac
