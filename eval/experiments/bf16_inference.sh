#!/usr/bin/env bash
# The network's products in bf16 (inputs rounded to bf16, f32 sums; AMX tiles where the CPU has
# them) against f32, with the default model as it ships (docs/RESULTS.md "Inference in bf16").
#
# Rule (written before either was evaluated): bf16 becomes the default model's inference precision
# (card field inference_precision) only if, on the validation pairs (remeshed person 7, --gt vts,
# 500 points), its mean error is at most f32's + 0.05 for each of network, network-zoomout and
# network-zoomout-select, both measured by this script on the same points. Otherwise f32 stays the
# default and bf16 stays an option (--precision bf16). The test pairs are run once with bf16,
# for the record, whichever way the rule falls.
# Usage: eval/experiments/bf16_inference.sh OUT_DIR [test]
#        (release build; CACHE=dir reuses preprocessed shapes)
set -euo pipefail
out=${1:?output directory}; split=${2:-validation}
bin=${BIN:-target/release/heatcorr}
cache=()
[ -n "${CACHE:-}" ] && cache=(--cache "$CACHE")
mkdir -p "$out"
model=models/default
methods=network,network-zoomout,network-zoomout-select
case $split in
  validation)
    for p in f32 bf16; do
      "$bin" eval --pairs eval/faust_remeshed_person7_pairs.txt --gt vts --sample 500 --model "$model" \
        --precision "$p" --method "$methods" "${cache[@]}" > "$out/$p.validation.json" 2> "$out/$p.validation.log"
    done ;;
  test)
    "$bin" eval --pairs eval/faust_registrations_test_pairs.txt --gt identity --sample 500 --model "$model" \
      --precision bf16 --method "$methods" "${cache[@]}" --plot "$out/bf16.test.svg" > "$out/bf16.test.json" 2> "$out/bf16.test.log" ;;
esac
