#!/usr/bin/env bash
# Left/right swaps and `--refine zoomout-select` (docs/RESULTS.md "Left/right swaps"): the network's map, ZoomOut
# from it, ZoomOut from the SHOT map, and the selection between the two by orientation score, on the
# tuning pairs (training people 0-7), the validation pairs (remeshed person 7, with flip rates) and the
# test pairs (people 8-9), for one model.
# Usage: eval/experiments/orientation_select.sh OUT_DIR [MODEL_DIR]   (release build; CACHE=dir reuses shapes)
set -euo pipefail
out=${1:?output directory}
model=${2:-models/default}
bin=${BIN:-target/release/heatcorr}
cache=()
[ -n "${CACHE:-}" ] && cache=(--cache "$CACHE")
methods=network,network-zoomout,network-zoomout-select,descriptor-zoomout
mkdir -p "$out"
for split in train:eval/faust_registrations_train_pairs.txt:identity \
             validation:eval/faust_remeshed_person7_pairs.txt:vts \
             test:eval/faust_registrations_test_pairs.txt:identity; do
  IFS=: read -r name pairs gt <<< "$split"
  "$bin" eval --pairs "$pairs" --gt "$gt" --sample 500 --model "$model" --method "$methods" \
    "${cache[@]}" --plot "$out/$name.svg" > "$out/$name.json" 2> "$out/$name.log"
done
