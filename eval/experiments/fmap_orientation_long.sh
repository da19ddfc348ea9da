#!/usr/bin/env bash
# The default model's run through the orientation-aware solve, twice as long (docs/RESULTS.md "Orientation in
# the solve"): the solve's skew form made a step about 0.94 s, so 1600 iterations fit a session.
#
# Arm (written before it was trained or evaluated):
#   long1600  the default's run (data, network, seed 1, 1500 vertices, --orientation 1000,
#             --fmap-orientation 100) for 1600 iterations, t = 0.01 for 0-799, then t = 0.001.
# Evaluated with the solve it was trained with (--fmap-orientation 100).
# Rule: it replaces the default only if, on the validation pairs (remeshed person 7, --gt vts, 500
# points), it beats the default as it ships (9.57 alone, 2.808 with zoomout-select) both alone and
# with zoomout-select. The test pairs are run once, and only if it does.
# Usage: eval/experiments/fmap_orientation_long.sh OUT_DIR [test]
#        (release build; CACHE=dir reuses preprocessed shapes)
set -euo pipefail
out=${1:?output directory}; split=${2:-validation}
source "$(dirname "$0")/faust_sets.sh"
arm=long1600
model="$out/$arm"
if [ ! -f "$model/model.safetensors" ]; then
  "$bin" train --data "${train_set[@]}" --validate "${val_set[@]}" --vertices 1500 --batch-norm \
    --lr 1e-3 --fmap-k 120 --checkpoint-every 0 --orientation 1000 --fmap-orientation 100 \
    --iterations 1600 --seed 1 --schedule 0:0.01,800:0.001 "${cache[@]}" --out "$model" \
    > "$out/$arm.train.log" 2>&1
fi
methods=network,network-zoomout,network-zoomout-select
case $split in
  validation) "$bin" eval --pairs eval/faust_remeshed_person7_pairs.txt --gt vts --sample 500 --model "$model" \
      --fmap-orientation 100 --method "$methods" "${cache[@]}" > "$out/$arm.validation.json" 2> "$out/$arm.validation.log" ;;
  test) "$bin" eval --pairs eval/faust_registrations_test_pairs.txt --gt identity --sample 500 --model "$model" \
      --fmap-orientation 100 --method "$methods" "${cache[@]}" --plot "$out/$arm.test.svg" > "$out/$arm.test.json" 2> "$out/$arm.test.log" ;;
esac
