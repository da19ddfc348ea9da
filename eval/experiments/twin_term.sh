#!/usr/bin/env bash
# The twin term (docs/RESULTS.md "Left from right across connectivity: the twin term").
#
# Written 2026-12-20 10:02 UTC, before any figure of this arm (the code, `train --twin`, was
# written this session; only its unit tests had run). Every arm since the oriented solve sits at
# 9.4-11.3 alone on the validation pairs, and the network-alone error is mostly partial left/right
# swaps of limbs. The heat-kernel loss cannot tell a swap from the truth (both are near-isometries),
# and the orientation term only weakly. The twin term adds a signal that can: each training shape
# gets a connectivity twin (its processing mesh simplified again by quadric collapse to 60, 70 or
# 80 % of its vertices, by index mod 3), and each step adds a pair of one shape and its twin under
# the soft-error loss, with the correspondence that the simplification knows (the same surface in
# one frame; Euclidean distances, x 100 so that the term reads as the soft error x 100). No
# annotation is used: a twin is made from the shape alone. On such a pair a swapped limb costs its
# full distance, so the features must tell left from right on the same surface whatever its
# triangles; the question is whether that carries over to pairs of different people and poses.
#
# train: the default's run (7 blocks, batch-statistics BN, seed 1, Adam 1e-3, 1500 vertices, 800
#    iterations, 0:0.01,400:0.001, --orientation 1000, --fmap-orientation 100, SHOT input, the
#    default's 150 shapes) plus --twin 100 --twin-fractions 0.6,0.7,0.8. The twin pairs come from a
#    random stream of their own, so the heat-kernel pairs are the default run's, step for step.
# Ship rule: it replaces the default only if, on the validation pairs (remeshed person 7, --gt vts,
#    500 points), it beats the default as it ships (9.57 alone, 2.808 with zoomout-select) both
#    alone and with zoomout-select. The test pairs are run once after validation whatever its
#    outcome, reported beside the default's 5.77 / 2.52 / 1.027, and not used to choose.
# Outcome (2026-12-20 10:46 UTC; training 1697 s with a test build sharing the machine, validation
# loss 40.8 -> 14.1 -> 9.59 at iterations 0/500/800 against the default's 40.8 -> 20.0 -> 15.0):
# validation 8.85 alone / 4.97 zoomout / 2.949 zoomout-select (the default 9.57 / 4.27 / 2.808):
# better alone, worse with zoomout-select, so not shipped. Test, once: 5.25 / 2.01 / 0.993 (the
# default 5.77 / 2.52 / 1.027).
#
# Second arm, written 2026-12-20 10:49 UTC after the first arm's validation AND test figures (so its
# test figure is not a clean one), before it was trained: WEIGHT = 1000, all else the same. Why: in
# the first arm the twin loss fell from 27 to about 18 by iteration 350 and rose to 21-32 after the
# switch to t = 0.001, where the heat-kernel term (100-170 there) outweighs it; at 1000 the two are
# of one size at the fine t. The same ship rule (beat the default as it ships on validation, alone
# and with zoomout-select); the test pairs once, whatever the outcome.
# Outcome (2026-12-20 11:54 UTC, a later session on the 2-core AMD EPYC, alone on the machine;
# training 987 s, validation loss 40.8 -> 11.75 -> 9.88): validation 8.18 alone / 4.01 zoomout /
# 2.811 zoomout-select (the default 9.57 / 4.27 / 2.808): better alone and with ZoomOut, worse by
# 0.003 with zoomout-select, so by the rule not shipped. Test, once: 4.47 / 1.33 / 0.935.
#
# Third arm, written 2026-12-20 11:56 UTC after both arms' validation and test figures (its test
# figure is not a clean one either), before it was trained: WEIGHT = 3000, all else the same. Why:
# from 100 to 1000 the validation error alone fell 8.85 -> 8.18 and the ZoomOut one 4.97 -> 4.01,
# with zoomout-select 2.949 -> 2.811; the question is whether the trend goes on when the twin term
# outweighs the heat-kernel term at both t. The same ship rule; the test pairs once, whatever the
# outcome.
# Outcome (2026-12-21 16:36 UTC, a later session on a 2-core AMD EPYC of the Zen 4 generation,
# alone on the machine; training 1413 s, validation loss 40.8 -> 13.46 -> 12.02): validation 8.00
# alone / 4.59 zoomout / 3.191 zoomout-select (the default 9.57 / 4.27 / 2.808): better alone,
# worse with ZoomOut and with zoomout-select, so not shipped. Test, once: 4.08 / 1.42 / 0.952.
# Usage: eval/experiments/twin_term.sh OUT_DIR train|validation|test [WEIGHT, default 100]
#        (release build; CACHE=dir reuses preprocessed shapes and twins)
set -euo pipefail
out=${1:?output directory}; step=${2:?train, validation or test}; weight=${3:-100}
source "$(dirname "$0")/faust_sets.sh"
name=twin
[ "$weight" = 100 ] || name="twin_w$weight"
model="$out/$name"
methods=network,network-zoomout,network-zoomout-select
case $step in
  train)
    "$bin" train --data "${train_set[@]}" --validate "${val_set[@]}" --vertices 1500 \
      --batch-norm --lr 1e-3 --fmap-k 120 --checkpoint-every 0 --orientation 1000 \
      --fmap-orientation 100 --iterations 800 --seed 1 --schedule 0:0.01,400:0.001 \
      --twin "$weight" --twin-fractions 0.6,0.7,0.8 \
      "${cache[@]}" --out "$model" > "$out/$name.train.log" 2>&1 ;;
  validation) "$bin" eval --pairs eval/faust_remeshed_person7_pairs.txt --gt vts --sample 500 --model "$model" \
      --fmap-orientation 100 --method "$methods" "${cache[@]}" > "$out/$name.validation.json" 2> "$out/$name.validation.log" ;;
  test) "$bin" eval --pairs eval/faust_registrations_test_pairs.txt --gt identity --sample 500 --model "$model" \
      --fmap-orientation 100 --method "$methods" "${cache[@]}" --plot "$out/$name.test.svg" > "$out/$name.test.json" 2> "$out/$name.test.log" ;;
esac
