#!/usr/bin/env bash
# zoomout-select's margin (docs/RESULTS.md "The selection's margin"): how much higher another
# start's orientation score must be than the network's before its answer replaces the network's.
#
# Written 2026-12-22 13:00 UTC, before the training pairs were run. Seen before writing it: on the 90
# validation pairs with the 6400-iteration default, the selection kept another start on 51 pairs,
# 46 of them by a lead below 0.008 in score (about 28 of 6890 vertices' signs) with errors within a
# few hundredths of ZoomOut's from the network, and gained nearly all of its advantage (1.755 ->
# 1.707) on the 5 pairs it won by 0.045-0.109; margins from 0.002 to 0.03 gave 1.704-1.705 there. On
# the test pairs zoomout-select (0.940) has been worse than plain ZoomOut (0.88); its per-pair
# choices on test were not looked at.
#
# Rule, fixed here: the margin is the one of 0, 0.0025, 0.005, 0.01, 0.02, 0.04, 0.08 with the
# lowest mean error on the 40 training pairs (eval/faust_registrations_train_pairs.txt, people 0-7,
# whose shapes the model was trained on without their correspondences), the smaller on a tie. It
# becomes the default (correspond::SELECT_MARGIN) only if on the 90 validation pairs it is no worse
# than margin 0. The test pairs are run once with it, whatever the outcome, and not used to choose.
# A margin's figure is computed from one run at margin 0: with margin d the answer is the network's
# ZoomOut (the network-zoomout method's map, which the selection computes the same way) wherever
# the kept start's lead is at most d, else the selection's. The test run uses --select-margin itself.
# Outcome (2026-12-22 14:16 UTC, the 6400-iteration default): on the 40 training pairs margin 0 gave
# the lowest error (1.060; 0.0025-0.08: 1.068-1.076, ZoomOut alone 1.076), so the default stays 0
# (the highest score wins). Test, once, at 0: 0.940, the same per pair as the default's own test run.
# Usage: eval/experiments/select_margin.sh OUT_DIR train|validation|test [MARGIN]
#        (release build; MODEL=dir, default models/default; CACHE=dir reuses preprocessed shapes)
set -euo pipefail
out=${1:?output directory}; step=${2:?train, validation or test}
bin=${BIN:-target/release/heatcorr}
model=${MODEL:-models/default}
cache=()
[ -n "${CACHE:-}" ] && cache=(--cache "$CACHE")
mkdir -p "$out"
methods=network-zoomout,network-zoomout-select
# mean error x100 of the selection at each margin, from an eval JSON with both methods
margins() {
  jq -r '
    (.results[] | select(.method == "network-zoomout") | .per_pair) as $z
    | (.results[] | select(.method == "network-zoomout-select") | .per_pair) as $s
    | [0, 0.0025, 0.005, 0.01, 0.02, 0.04, 0.08][] as $d
    | [range($s | length) as $i
       | $s[$i] as $p | $p.selection as $c
       | if $c.chosen != "network" and ($c[$c.chosen].score - $c.network.score) > $d
         then $p.mean_error_x100 else $z[$i].mean_error_x100 end]
    | "margin \($d): \(add / length)"' "$1"
}
case $step in
  train|validation)
    if [ "$step" = train ]; then pairs=(eval/faust_registrations_train_pairs.txt --gt identity)
    else pairs=(eval/faust_remeshed_person7_all_pairs.txt --gt vts); fi
    "$bin" eval --pairs "${pairs[@]}" --sample 500 --model "$model" --select-margin 0 \
      --method "$methods" "${cache[@]}" > "$out/$step.json" 2> "$out/$step.log"
    margins "$out/$step.json" | tee "$out/$step.margins.txt" ;;
  test)
    "$bin" eval --pairs eval/faust_registrations_test_pairs.txt --gt identity --sample 500 \
      --model "$model" --select-margin "${3:?the margin chosen on the training pairs}" \
      --method network-zoomout-select "${cache[@]}" --plot "$out/test.svg" \
      > "$out/test.json" 2> "$out/test.log" ;;
esac
