#!/usr/bin/env bash
# Heat-diffused SHOT as the network's input (docs/RESULTS.md "Heat-diffused SHOT as the network's input").
#
# Written 2026-12-20 01:07 UTC, before any figure. FM-Net's residual blocks act on one vertex at a
# time: all the spatial context the network sees is SHOT's support. Diffusion is linear and
# intrinsic, so it keeps SHOT's handedness while summing it over a wider region
# (`descriptors::diffusion`: each row normalise((1 - BETA) SHOT + BETA normalise(D_T SHOT)),
# D_T = Phi exp(-T Lambda) Phi^T M in the model's 120 eigenpairs).
#
# 1. probe (no network): eval --method descriptor-nn on the 40 tuning pairs
#    (eval/faust_registrations_train_pairs.txt, --gt identity, 500 points) for SHOT as it is and
#    (T, BETA) in {0, 0.001, 0.003} x {0.5, 1}; the validation pairs (--gt vts) too, for the flip
#    rate, reported and not used to choose. Choice: the lowest tuning mean; an arm is trained only if
#    it beats SHOT's tuning mean by at least 10 % (relative).
# 2. arm: the default's run (150 shapes, 7 blocks, batch-statistics BN, seed 1, Adam 1e-3, 1500
#    vertices, 800 iterations, 0:0.01,400:0.001, --orientation 1000, --fmap-orientation 100) with
#    --input-diffusion at the choice. It replaces the default only if, on the validation pairs
#    (remeshed person 7, --gt vts, 500 points), it beats the default as it ships (9.57 alone, 2.808
#    with zoomout-select) both alone and with zoomout-select. The test pairs are run once, only then.
# Outcome (2026-12-20 01:43 UTC): the gate failed (best tuning variant t = 0.003, beta = 0.5: 14.93
# against 15.68 for SHOT, 4.8 %), so the arm was not trained and `train --input-diffusion` was not
# added to the code: the train, validation and test steps below did not run as they stood.
# Second registration (2026-12-20 03:51 UTC, a later session, before the arm's first iteration):
# the arm of step 2 is trained after all, at the probe's tuning choice (T, BETA) = (0.003, 0.5),
# with `train --input-diffusion` added. Why, against the gate: on the validation pairs every
# diffused variant beat raw SHOT (the probe's figures above), which the first rule said not to use
# to choose; so this arm's validation figure is not a clean one, and the choice of arm is stated
# here as made after seeing it. Ship rule unchanged (step 2: beat 9.57 alone and 2.808 with
# zoomout-select on the validation pairs). The test pairs are run once after validation whatever
# its outcome, reported beside the default's 5.77 / 1.027, and not used to choose.
# Outcome (2026-12-20 05:26 UTC): validation 11.31 alone / 3.418 with zoomout-select (the default
# 9.57 / 2.808): not shipped. Test, once: 5.45 alone / 2.17 zoomout / 1.194 zoomout-select.
# Usage: eval/experiments/input_diffusion.sh OUT_DIR probe
#        eval/experiments/input_diffusion.sh OUT_DIR train T,BETA
#        eval/experiments/input_diffusion.sh OUT_DIR validation|test
#        (release build; CACHE=dir reuses preprocessed shapes)
set -euo pipefail
out=${1:?output directory}; step=${2:?probe, train, validation or test}
source "$(dirname "$0")/faust_sets.sh"
model="$out/diffused"
methods=network,network-zoomout,network-zoomout-select
case $step in
  probe)
    for v in none 0,0.5 0,1 0.001,0.5 0.001,1 0.003,0.5 0.003,1; do
      d=(); [ "$v" != none ] && d=(--descriptor-diffusion "$v")
      "$bin" eval --pairs eval/faust_registrations_train_pairs.txt --gt identity --sample 500 \
        --method descriptor-nn "${d[@]}" "${cache[@]}" > "$out/probe.$v.tuning.json" 2> "$out/probe.$v.tuning.log"
      "$bin" eval --pairs eval/faust_remeshed_person7_pairs.txt --gt vts --sample 500 \
        --method descriptor-nn "${d[@]}" "${cache[@]}" > "$out/probe.$v.validation.json" 2> "$out/probe.$v.validation.log"
    done ;;
  train)
    "$bin" train --data "${train_set[@]}" --validate "${val_set[@]}" --vertices 1500 --batch-norm \
      --lr 1e-3 --fmap-k 120 --checkpoint-every 0 --orientation 1000 --fmap-orientation 100 \
      --iterations 800 --seed 1 --schedule 0:0.01,400:0.001 --input-diffusion "${3:?T,BETA}" \
      "${cache[@]}" --out "$model" > "$out/diffused.train.log" 2>&1 ;;
  validation) "$bin" eval --pairs eval/faust_remeshed_person7_pairs.txt --gt vts --sample 500 --model "$model" \
      --fmap-orientation 100 --method "$methods" "${cache[@]}" > "$out/diffused.validation.json" 2> "$out/diffused.validation.log" ;;
  test) "$bin" eval --pairs eval/faust_registrations_test_pairs.txt --gt identity --sample 500 --model "$model" \
      --fmap-orientation 100 --method "$methods" "${cache[@]}" --plot "$out/diffused.test.svg" > "$out/diffused.test.json" 2> "$out/diffused.test.log" ;;
esac
