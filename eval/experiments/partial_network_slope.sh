#!/usr/bin/env bash
# The network's own map for a partial source through a slanted functional map (docs/RESULTS.md
# "Slanted ZoomOut for partial sources", its last paragraph).
#
# Written 2026-12-22 04:16 UTC, before either arm was run on any pair.
#
# Why: slanted ZoomOut (partial_zoomout.sh) won because a part has about k s eigenfunctions for the
# whole's k (s = area share). The network's map for a partial source (refine none) still uses the
# square k x k pullback: its point map compares all k of the part's eigenfunctions. The arm keeps
# the network's solve as it is (square; the orientation-aware solve needs square operators) and
# takes the point map from its first round(k s) source columns, C_XY[:, :round(k s)] (the same cut
# the slanted ZoomOut's first step makes of its start). Square = --zoomout-slope 1 (the flag sets
# the slope of every map of a partial source, the network's included).
#
# Rule: on the 10 tuning pairs of partial_sources.sh (20 % cuts, 500 points a pair,
# --partial-scale target --partial-source, the default model), the slanted network map becomes the
# default for partial sources only if it lowers the network-alone mean error x100 by at least 0.1.
# The test pairs are then run once with the default (whatever it is) for the network alone and
# reported beside 8.19; nothing is chosen on them.
# Outcome on the tuning pairs (2026-12-22 04:20 UTC, the default model): network alone 7.444
# (square) -> 6.967 (slanted), better on 8 of 10 pairs: the rule is met, the slanted point map is
# the default for partial sources. Test, run once (04:22 UTC, 40 pairs, the cuts of
# partial_sources.sh): 8.19 -> 7.70 (intra 6.95 / inter 8.45), better on 34 of 40 pairs.
# JSON in eval/experiments/partial_network_slope/.
# Usage: eval/experiments/partial_network_slope.sh OUT_DIR tune|test square|slanted [MODEL]
#        (release build; CACHE=dir reuses preprocessed shapes)
set -euo pipefail
out=${1:?output directory}; split=${2:?tune or test}; arm=${3:?square or slanted}; model=${4:-models/default}
bin=${BIN:-target/release/heatcorr}
cache=()
[ -n "${CACHE:-}" ] && cache=(--cache "$CACHE")
mkdir -p "$out"
case $arm in
  square) slope=(--zoomout-slope 1) ;;
  slanted) slope=() ;;
  *) echo "square or slanted" >&2; exit 2 ;;
esac
case $split in
  tune) pairs="$out/tune10_pairs.txt"; awk 'NR%4==1' eval/faust_registrations_train_pairs.txt > "$pairs" ;;
  test) pairs=eval/faust_registrations_test_pairs.txt ;;
  *) echo "tune or test" >&2; exit 2 ;;
esac
"$bin" eval --pairs "$pairs" --gt identity --sample 500 --model "$model" \
  --partial 0.2 --partial-scale target --partial-source "${slope[@]}" \
  --method network "${cache[@]}" \
  --plot "$out/partial20_network_$arm.$split.svg" > "$out/partial20_network_$arm.$split.json" 2> "$out/partial20_network_$arm.$split.log"
