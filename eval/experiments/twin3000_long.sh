#!/usr/bin/env bash
# The twin term at W = 3000 for 1600 iterations, judged on all 90 validation pairs (docs/RESULTS.md "The
# twin term for twice as long, judged on 90 validation pairs").
#
# Written 2026-12-21 21:10 UTC, before this arm was trained. It was chosen after every twin arm's
# validation and test figures (twin_term.sh, twin_long.sh), so its test figure is not a clean one.
#
# Why this arm: at 800 iterations the network alone fell monotonically in the twin weight (test
# 5.77 / 5.25 / 4.47 / 4.08 for W = 0 / 100 / 1000 / 3000; validation 9.57 / 8.85 / 8.18 / 8.00),
# and doubling the iterations at W = 1000 lowered it again (test 4.47 -> 3.94, the shipped
# default). The network-alone goal (<= 3) is the one left, so the arm is the shipped default's run
# with only the weight changed: W = 3000, 1600 iterations, t = 0.01 for 0-799 and 0.001 from 800;
# everything else as twin_long.sh (7 blocks, batch-statistics BN, seed 1, Adam 1e-3, 1500
# vertices, --orientation 1000, --fmap-orientation 100, SHOT input, the default's 150 shapes).
# The risk, seen at 800 iterations: W = 3000 was worse with zoomout-select on the 10 old pairs
# (3.191 against 2.811, mostly one pair), which the 90 pairs now measure more robustly.
#
# Ship rule: the arm replaces the default only if, on the 90 validation pairs
# (eval/faust_remeshed_person7_all_pairs.txt, --gt vts, 500 points a pair), it is better than the
# default as it ships both alone and with zoomout-select (the default's figures on the 90 pairs:
# twin_long/twin_w1000_long1600.validation90.json, 7.13 alone and 2.216 with zoomout-select).
# The test pairs are run once after validation whatever its outcome and not used to choose.
#
# Outcome (2026-12-21 22:48 UTC; training 3464 s on a 2-core AMD EPYC of the Zen 4 generation,
# release builds sharing the machine for about a third of it; validation loss 40.8 -> 9.28 ->
# 10.97 -> 12.19 at iterations 0/500/1000/1600): on the 90 pairs 6.15 alone / 2.45 zoomout /
# 2.116 zoomout-select against the default's 7.13 / 2.44 / 2.216: better in both rule columns, so
# it is the default now (models/default; the W = 1000 model's weights stay in the history at
# 06b3508). Test, once: 3.53 (intra 2.82 / inter 4.25) / 1.32 / 0.988 (the W = 1000 default 3.94 /
# 1.33 / 0.955).
# Usage: eval/experiments/twin3000_long.sh OUT_DIR train|validation|test
#        (release build; CACHE=dir reuses preprocessed shapes and twins)
set -euo pipefail
out=${1:?output directory}; step=${2:?train, validation or test}
source "$(dirname "$0")/faust_sets.sh"
name=twin_w3000_long1600
model="$out/$name"
methods=network,network-zoomout,network-zoomout-select
val90=eval/faust_remeshed_person7_all_pairs.txt
case $step in
  train)
    "$bin" train --data "${train_set[@]}" --validate "${val_set[@]}" --vertices 1500 \
      --batch-norm --lr 1e-3 --fmap-k 120 --checkpoint-every 0 --orientation 1000 \
      --fmap-orientation 100 --iterations 1600 --seed 1 --schedule 0:0.01,800:0.001 \
      --twin 3000 --twin-fractions 0.6,0.7,0.8 \
      "${cache[@]}" --out "$model" > "$out/$name.train.log" 2>&1 ;;
  validation)
    "$bin" eval --pairs "$val90" --gt vts --sample 500 --model "$model" --fmap-orientation 100 \
      --method "$methods" "${cache[@]}" > "$out/$name.validation90.json" 2> "$out/$name.validation90.log" ;;
  test) "$bin" eval --pairs eval/faust_registrations_test_pairs.txt --gt identity --sample 500 --model "$model" \
      --fmap-orientation 100 --method "$methods" "${cache[@]}" --plot "$out/$name.test.svg" > "$out/$name.test.json" 2> "$out/$name.test.log" ;;
esac
