#!/usr/bin/env bash
# Training on more connectivities (docs/RESULTS.md "More connectivities in training").
#
# Written 2026-12-20 07:00 UTC, before any figure of this arm. The diffused-input arm
# (input_diffusion.sh) was better than the default on the test pairs, whose connectivity half the
# training set shares, and worse on the validation pairs, whose connectivity no training shape has:
# a sign that what the network learns depends on the discretisation (SHOT's histograms and the
# eigenbasis both do). This arm asks whether more connectivities in training close that gap.
#
# prepare: each FAUST registration 000-079 (people 0-7, the default's training people), simplified by
#    quadric edge collapse to a vertex budget of 4000, 5000 or 6000 (by index mod 3) and written out
#    as its processing mesh (`preprocess --export-mesh`): 80 more shapes, each with its own
#    connectivity, none of which the validation or test shapes have.
# train: the default's run (7 blocks, batch-statistics BN, seed 1, Adam 1e-3, 1500 vertices, 800
#    iterations, 0:0.01,400:0.001, --orientation 1000, --fmap-orientation 100, SHOT input) on the
#    default's 150 shapes plus those 80 (230 shapes); validation loss on remeshed person 7 as before.
# Ship rule: it replaces the default only if, on the validation pairs (remeshed person 7, --gt vts,
#    500 points), it beats the default as it ships (9.57 alone, 2.808 with zoomout-select) both
#    alone and with zoomout-select. The test pairs are run once after validation whatever its
#    outcome, reported beside the default's 5.77 / 2.52 / 1.027, and not used to choose.
# Outcome (2026-12-20 09:04 UTC): validation 10.17 alone / 7.30 zoomout / 3.494 zoomout-select (the
# default 9.57 / 4.27 / 2.808): not shipped. Test, once: 6.23 / 2.66 / 1.436.
# Usage: eval/experiments/remesh_augmentation.sh OUT_DIR prepare|train|validation|test
#        (release build; CACHE=dir reuses preprocessed shapes)
set -euo pipefail
out=${1:?output directory}; step=${2:?prepare, train, validation or test}
source "$(dirname "$0")/faust_sets.sh"
mkdir -p "$out/simplified"
budgets=(4000 5000 6000)
augmented=()
for i in $(seq 0 79); do
  augmented+=("$out/simplified/tr_reg_$(printf %03d "$i")_s${budgets[i % 3]}.off")
done
model="$out/augmented"
methods=network,network-zoomout,network-zoomout-select
case $step in
  prepare)
    for i in $(seq 0 79); do
      "$bin" preprocess "$data/registrations/tr_reg_$(printf %03d "$i").off" --k 10 \
        --vertex-budget "${budgets[i % 3]}" --export-mesh "${augmented[i]}" > /dev/null
    done ;;
  train)
    "$bin" train --data "${train_set[@]}" "${augmented[@]}" --validate "${val_set[@]}" --vertices 1500 \
      --batch-norm --lr 1e-3 --fmap-k 120 --checkpoint-every 0 --orientation 1000 \
      --fmap-orientation 100 --iterations 800 --seed 1 --schedule 0:0.01,400:0.001 \
      "${cache[@]}" --out "$model" > "$out/augmented.train.log" 2>&1 ;;
  validation) "$bin" eval --pairs eval/faust_remeshed_person7_pairs.txt --gt vts --sample 500 --model "$model" \
      --fmap-orientation 100 --method "$methods" "${cache[@]}" > "$out/augmented.validation.json" 2> "$out/augmented.validation.log" ;;
  test) "$bin" eval --pairs eval/faust_registrations_test_pairs.txt --gt identity --sample 500 --model "$model" \
      --fmap-orientation 100 --method "$methods" "${cache[@]}" --plot "$out/augmented.test.svg" > "$out/augmented.test.json" 2> "$out/augmented.test.log" ;;
esac
