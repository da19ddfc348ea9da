#!/usr/bin/env bash
# The orientation-aware term in the functional-map solve at inference (`--fmap-orientation W`,
# fmap_layer::functional_map_oriented) with the shipped model, no retraining.
#
# Rule, written before the first evaluation: evaluate W in {0.1, 1, 10, 100} on the validation pairs
# (remeshed person 7, --gt vts, 500 points per pair) with the network alone; pick the W with the
# lowest network-alone validation error. It becomes the default (match, eval, service) only if it
# beats W = 0 on validation both alone and with zoomout-select. The test split is run once, for the
# picked W only, and reported whether or not it becomes the default.
# Amendment, written after the first grid and before the next: the error fell monotonically to the
# grid's edge (W = 100), so the grid is extended by W in {1000, 10000} and the pick is the lowest
# network-alone validation error over all six.
#
# Usage: eval/experiments/fmap_orientation.sh OUT_DIR (validation|test W)   (release build; CACHE=dir)
set -euo pipefail
out=$1; split=${2:-validation}; mkdir -p "$out"
bin=${BIN:-target/release/heatcorr}
cache=(); [ -n "${CACHE:-}" ] && cache=(--cache "$CACHE")
case $split in
  validation)
    for w in ${WEIGHTS:-0.1 1 10 100 1000 10000}; do
      "$bin" eval --pairs eval/faust_remeshed_person7_pairs.txt --gt vts --sample 500 \
        --method network --fmap-orientation "$w" "${cache[@]}" \
        > "$out/w$w.validation.json" 2> "$out/w$w.validation.log"
    done ;;
  validation-select)
    w=$3
    "$bin" eval --pairs eval/faust_remeshed_person7_pairs.txt --gt vts --sample 500 \
      --method network,network-zoomout,network-zoomout-select --fmap-orientation "$w" "${cache[@]}" \
      > "$out/w$w.validation-all.json" 2> "$out/w$w.validation-all.log" ;;
  test)
    w=$3
    "$bin" eval --pairs eval/faust_registrations_test_pairs.txt --gt identity --sample 500 \
      --method network,network-zoomout,network-zoomout-select --fmap-orientation "$w" "${cache[@]}" \
      --plot "$out/w$w.test.svg" > "$out/w$w.test.json" 2> "$out/w$w.test.log" ;;
  *) echo "unknown split $split" >&2; exit 2 ;;
esac
