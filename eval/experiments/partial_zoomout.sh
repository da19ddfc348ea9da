#!/usr/bin/env bash
# ZoomOut for a partial source with a slanted (rectangular) functional map (docs/RESULTS.md "Slanted
# ZoomOut for partial sources").
#
# Written 2026-12-22 03:56 UTC (committed 2f09774), before either arm was run on any pair.
#
# Why: a part X of a whole Y has fewer eigenfunctions below a given frequency than the whole, in
# proportion to its area (Weyl's law: lambda_i ~ 4 pi i / area), so the functional map between the
# part and the whole is slanted: with k_Y eigenfunctions of the whole, about k_Y a_X / a_Y of the
# part's correspond to them (Rodola et al. 2017, partial functional maps). ZoomOut grows square maps
# (k x k); the part's extra k (1 - a_X / a_Y) eigenfunctions have no counterpart and add noise to
# every nearest-neighbour search. The arm: at each ZoomOut size k the whole's basis has k functions
# and the part's round(k s), s = a_X / a_Y (the part's area over the whole's, both at the whole's
# scale, from the lumped masses; `--zoomout-slope S` sets s by hand, 1 = square).
#
# Rule: on the 10 tuning pairs of partial_sources.sh (every fourth line of
# eval/faust_registrations_train_pairs.txt, training people; 20 % of each source's area cut, 500
# points a pair, --partial-scale target --partial-source, the default model), the slanted arm
# becomes the default for partial sources only if it lowers the mean error x100 of network +
# ZoomOut by at least 0.1 and does not raise zoomout-select's. The test pairs (FAUST registrations
# 080-099, the cuts and seeds of partial_sources.sh) are then run once with the default (whatever
# it is) for ZoomOut and zoomout-select and reported beside the square figures (4.99 / 4.12);
# nothing is chosen on them.
# Outcome on the tuning pairs (2026-12-22 04:06 UTC, the default model, twin W = 10000): network +
# ZoomOut 4.375 (square) -> 3.131 (slanted), zoomout-select 2.887 -> 2.621; slanted better on 7 of
# the 10 pairs with ZoomOut, worse on 3 (8.4 -> 1.6 and 6.7 -> 1.5 the largest gains, 1.2 -> 3.6
# the largest loss). The rule is met: slanted ZoomOut is the default for partial sources
# (`CorrespondOptions::zoomout_slope` None). Test, run once (04:15 UTC, 40 pairs, the cuts of
# partial_sources.sh): ZoomOut 4.99 -> 3.96 (intra 2.47 / inter 5.45), zoomout-select 4.12 -> 2.46
# (intra 1.10 / inter 3.81); near the cut 8.34 -> 4.69 and 7.50 -> 3.68.
# JSON in eval/experiments/partial_zoomout/.
# Usage: eval/experiments/partial_zoomout.sh OUT_DIR tune|test square|slanted [MODEL]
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
  --method network-zoomout,network-zoomout-select "${cache[@]}" \
  --plot "$out/partial20_$arm.$split.svg" > "$out/partial20_$arm.$split.json" 2> "$out/partial20_$arm.$split.log"
