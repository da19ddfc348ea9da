#!/usr/bin/env bash
# The orientation-aware training term (docs/RESULTS.md "Left/right swaps"): the shipped model's run (same data,
# network, seed, schedule and 800 iterations) plus `--orientation W`, evaluated on the validation pairs
# (remeshed person 7, with flip rates) and, for the weight chosen there, the test pairs.
# Usage: eval/experiments/orientation_term.sh OUT_DIR W [test]   (release build; CACHE=dir reuses shapes)
set -euo pipefail
out=${1:?output directory}; w=${2:?weight}; split=${3:-validation}
source "$(dirname "$0")/faust_sets.sh"
model="$out/w$w"
if [ ! -f "$model/model.safetensors" ]; then
  "$bin" train --data "${train_set[@]}" --validate "${val_set[@]}" --iterations 800 --vertices 1500 \
    --batch-norm --seed 1 --lr 1e-3 --fmap-k 120 --checkpoint-every 0 --schedule 0:0.01,400:0.001 \
    --orientation "$w" "${cache[@]}" --out "$model" > "$out/w$w.train.log" 2>&1
fi
methods=network,network-zoomout,network-zoomout-select
case $split in
  validation) "$bin" eval --pairs eval/faust_remeshed_person7_pairs.txt --gt vts --sample 500 --model "$model" \
      --method "$methods" "${cache[@]}" > "$out/w$w.validation.json" 2> "$out/w$w.validation.log" ;;
  test) "$bin" eval --pairs eval/faust_registrations_test_pairs.txt --gt identity --sample 500 --model "$model" \
      --method "$methods" "${cache[@]}" --plot "$out/w$w.test.svg" > "$out/w$w.test.json" 2> "$out/w$w.test.log" ;;
  *) echo "unknown split $split" >&2; exit 2 ;;
esac
