#!/usr/bin/env bash
# Partial sources scaled as the whole and solved as the pullback (docs/RESULTS.md "Partial sources
# at the whole's scale").
#
# Written 2026-12-22 01:10 UTC, before the test pairs were run with either change.
#
# The choice was made on 10 of the 40 tuning pairs (eval/faust_registrations_train_pairs.txt, every
# fourth line: 5 intra- and 5 inter-person pairs of the training people 0-7), 20 % of each source's
# area cut (--partial 0.2), 500 points a pair, the default model of 2026-12-21 (twin W = 3000),
# mean error x100 of the network alone / with ZoomOut:
#   own unit area, forward solve (as before)        10.96 / 6.14
#   own unit area, pullback solve                   9.91 / 5.61
#   the target's area, forward solve                9.14 / 4.66
#   the target's area, pullback solve               7.81 / 3.29
# so `match --partial-source` does both. The test pairs (FAUST registrations 080-099, 40 pairs,
# the same cut and seeds as eval/evalbench/faust_test_partial20.json) are run once with each of the
# two ends, old and new, for the network alone, ZoomOut, zoomout-select and SHOT + ZoomOut, and
# reported beside the full-shape figures; nothing is chosen on them.
# Outcome (2026-12-22 02:06 UTC, the default since that day, twin W = 10000; its full-shape test
# figures 3.55 / 1.66 / 0.887): network / ZoomOut / zoomout-select / SHOT + ZoomOut
#   old 13.56 / 7.91 / 5.88 / 7.06      new 8.19 / 4.99 / 4.12 / 5.17
# JSON and curves in eval/experiments/partial_sources/.
# Usage: eval/experiments/partial_sources.sh OUT_DIR old|new [MODEL]
#        (release build; CACHE=dir reuses preprocessed shapes)
set -euo pipefail
out=${1:?output directory}; arm=${2:?old or new}; model=${3:-models/default}
bin=${BIN:-target/release/heatcorr}
cache=()
[ -n "${CACHE:-}" ] && cache=(--cache "$CACHE")
mkdir -p "$out"
case $arm in
  old) flags=(--partial-scale unit) ;;
  new) flags=(--partial-scale target --partial-source) ;;
  *) echo "old or new" >&2; exit 2 ;;
esac
"$bin" eval --pairs eval/faust_registrations_test_pairs.txt --gt identity --sample 500 --model "$model" \
  --partial 0.2 "${flags[@]}" --method network,network-zoomout,network-zoomout-select,descriptor-zoomout \
  "${cache[@]}" --plot "$out/partial20_$arm.test.svg" > "$out/partial20_$arm.test.json" 2> "$out/partial20_$arm.test.log"
