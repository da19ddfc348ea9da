#!/usr/bin/env bash
# The shipped default trained on for another 1600 iterations (docs/RESULTS.md "The default trained
# on").
#
# Written 2026-12-22 05:45 UTC, before this arm was trained. It was chosen after every earlier arm's
# validation and test figures (twin_term.sh, twin_long.sh, twin3000_long.sh, twin10000_long.sh), so
# its test figure is not a clean one.
#
# Why this arm: the network alone (3.55 on test, goal 3) is the goal left. Doubling the iterations
# at twin W = 1000 lowered it on both splits (800 -> 1600: validation 8.18 -> 7.13 on 10 pairs,
# test 4.47 -> 3.94), and the default's own run had not converged when it stopped: its twin term,
# averaged over 100 iterations, still fell from 1209 (800-899) to 1028 (1500-1599) at t = 0.001.
# Another 1600-iteration run from scratch would take twice the time this session has, so the arm
# continues the default (--init models/default: its weights, fresh Adam moments) for 1600 iterations
# at the schedule's last t = 0.001 throughout, with every term and weight as it was trained (7 blocks,
# batch-statistics BN, 1500 vertices, --orientation 1000, --fmap-orientation 100, --twin 10000
# --twin-fractions 0.6,0.7,0.8, the same 150 shapes), a new seed (2: new pairs and subsets, not a
# replay of the first run's), and half the learning rate (5e-4, since the run starts where the
# first one ended rather than from an initialisation). The risk: the heat-kernel fit keeps giving way
# to the twin term (its validation loss at t = 0.01 rose 17.1 -> 20.7 over the first run's second
# half), and plain ZoomOut got worse when the twin weight rose.
#
# Ship rule (the same as twin10000_long.sh): the arm replaces the default only if, on the 90
# validation pairs (eval/faust_remeshed_person7_all_pairs.txt, --gt vts, 500 points a pair), it is
# better than the default as it ships both alone and with zoomout-select (the default's figures on
# the 90 pairs: twin10000_long/twin_w10000_long1600.validation90.json, 5.84 alone and 2.100 with
# zoomout-select). The test pairs are run once after validation whatever its outcome and not used
# to choose.
# Outcome (2026-12-22 07:07 UTC; training 1802 s on a 2-core AMD EPYC of the Zen 4 generation, alone
# on it; validation loss at t = 0.001 75.9 -> 71.6 -> 74.6 -> 72.5 at iterations 0/500/1000/1600):
# on the 90 pairs 5.03 alone / 2.21 zoomout / 2.006 zoomout-select against the default's 5.84 /
# 2.85 / 2.100: better in both rule columns (and in the third), so it is the default now
# (models/default; the 1600-iteration model's weights stay in the history at 34e0a30). Test, once:
# 2.95 (intra 2.46 / inter 3.44) / 1.49 / 0.925 (the default before 3.55 / 1.66 / 0.887).
# Usage: eval/experiments/twin10000_continued.sh OUT_DIR train|validation|test
#        (release build; CACHE=dir reuses preprocessed shapes and twins; INIT=dir the model to
#        continue, default models/default)
set -euo pipefail
out=${1:?output directory}; step=${2:?train, validation or test}
source "$(dirname "$0")/faust_sets.sh"
name=twin_w10000_continued3200
model="$out/$name"
methods=network,network-zoomout,network-zoomout-select
val90=eval/faust_remeshed_person7_all_pairs.txt
case $step in
  train)
    "$bin" train --data "${train_set[@]}" --validate "${val_set[@]}" --vertices 1500 \
      --batch-norm --lr 5e-4 --fmap-k 120 --checkpoint-every 0 --orientation 1000 \
      --fmap-orientation 100 --iterations 1600 --seed 2 --schedule 0:0.001 \
      --twin 10000 --twin-fractions 0.6,0.7,0.8 --init "${INIT:-models/default}" \
      "${cache[@]}" --out "$model" > "$out/$name.train.log" 2>&1 ;;
  validation)
    "$bin" eval --pairs "$val90" --gt vts --sample 500 --model "$model" --fmap-orientation 100 \
      --method "$methods" "${cache[@]}" > "$out/$name.validation90.json" 2> "$out/$name.validation90.log" ;;
  test) "$bin" eval --pairs eval/faust_registrations_test_pairs.txt --gt identity --sample 500 --model "$model" \
      --fmap-orientation 100 --method "$methods" "${cache[@]}" --plot "$out/$name.test.svg" > "$out/$name.test.json" 2> "$out/$name.test.log" ;;
esac
