#!/usr/bin/env bash
# The twin term for twice as long, judged on all 90 validation pairs (docs/RESULTS.md "Left from right across
# connectivity: the twin term").
#
# Written 2026-12-21 18:00 UTC, before this arm was trained and before any model was evaluated on
# the 90 pairs. It was chosen after the three twin arms' validation and test figures
# (eval/experiments/twin_term.sh), so its test figure is not a clean one.
#
# Why this arm: the twin term at W = 1000 lowered the validation error alone (9.57 -> 8.18) and
# with ZoomOut (4.27 -> 4.01) and left zoomout-select where it was (2.811 against 2.808); the
# default's run made twice as long (fmap_orientation_long.sh, no twin term) was worse alone (10.00)
# and better with zoomout-select (2.581). The arm is the two together: the twin_term.sh run at
# W = 1000 for 1600 iterations with t = 0.01 for 0-799 and t = 0.001 from 800, the long arm's
# schedule. Everything else is the default's (7 blocks, batch-statistics BN, seed 1, Adam 1e-3,
# 1500 vertices, --orientation 1000, --fmap-orientation 100, SHOT input, the default's 150 shapes).
#
# Why 90 validation pairs: on the 10 pairs of faust_remeshed_person7_pairs.txt the zoomout-select
# mean was set by two pairs on which every model's selection fails (076 -> 077, 077 -> 078), so
# the rule's second column measured those two pairs more than the network. This arm and the
# default are judged on eval/faust_remeshed_person7_all_pairs.txt, every ordered pair of remeshed
# person 7 (the 10 pairs among them); the change was decided after the twin arms' figures and
# before any figure on the 90 pairs. The 10-pair figures are reported beside them.
#
# Ship rule: the arm replaces the default only if, on the 90 validation pairs (--gt vts, 500 points
# a pair), it is better than the default as it ships both alone and with zoomout-select (the
# default's figures on the 90 pairs come from step `baseline`, run before the arm is evaluated).
# The test pairs are run once after validation whatever its outcome and not used to choose.
#
# Outcome (2026-12-21 20:29 UTC; training 5885 s on a 2-core AMD EPYC of the Zen 4 generation, a CI
# run and the baseline evaluation sharing the machine for most of it; validation loss 40.8 -> 6.09
# -> 9.89 -> 9.70 at iterations 0/500/1000/1600): on the 90 pairs 7.13 alone / 2.44 zoomout /
# 2.216 zoomout-select against the default's 9.37 / 4.71 / 2.566 (its 10 pairs inside the 90:
# 9.57 / 4.27 / 2.808 as before; the arm's 7.47 / 2.16 / 2.789): better in both rule columns, so it
# is the default now (models/default; the default before is models/oriented). Test, once: 3.94 /
# 1.33 / 0.955 (the default before 5.77 / 2.52 / 1.027).
# Usage: eval/experiments/twin_long.sh OUT_DIR baseline|train|validation|validation10|test
#        (release build; CACHE=dir reuses preprocessed shapes and twins)
set -euo pipefail
out=${1:?output directory}; step=${2:?baseline, train, validation, validation10 or test}
source "$(dirname "$0")/faust_sets.sh"
name=twin_w1000_long1600
model="$out/$name"
methods=network,network-zoomout,network-zoomout-select
val90=eval/faust_remeshed_person7_all_pairs.txt
validate() { # model, pairs file, json
  "$bin" eval --pairs "$2" --gt vts --sample 500 --model "$1" --fmap-orientation 100 \
    --method "$methods" "${cache[@]}" > "$3" 2> "${3%.json}.log"
}
case $step in
  baseline) validate models/default "$val90" "$out/default.validation90.json" ;;
  train)
    "$bin" train --data "${train_set[@]}" --validate "${val_set[@]}" --vertices 1500 \
      --batch-norm --lr 1e-3 --fmap-k 120 --checkpoint-every 0 --orientation 1000 \
      --fmap-orientation 100 --iterations 1600 --seed 1 --schedule 0:0.01,800:0.001 \
      --twin 1000 --twin-fractions 0.6,0.7,0.8 \
      "${cache[@]}" --out "$model" > "$out/$name.train.log" 2>&1 ;;
  validation) validate "$model" "$val90" "$out/$name.validation90.json" ;;
  validation10) validate "$model" eval/faust_remeshed_person7_pairs.txt "$out/$name.validation.json" ;;
  test) "$bin" eval --pairs eval/faust_registrations_test_pairs.txt --gt identity --sample 500 --model "$model" \
      --fmap-orientation 100 --method "$methods" "${cache[@]}" --plot "$out/$name.test.svg" > "$out/$name.test.json" 2> "$out/$name.test.log" ;;
esac
