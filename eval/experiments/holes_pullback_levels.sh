#!/usr/bin/env bash
# Should the service take the pullback path for holed sources on its own? (docs/RESULTS.md "Degraded
# sources (issue 33)"). holes_pullback.sh measured it at one level (10 % of the area); this measures
# the two others before the service chooses it by itself.
#
# Written before either arm below was run on any pair at these levels.
#
# Arms, on the validation pairs (FAUST remeshed 5k, person 7, --gt vts, 500 points a pair), the
# default model, the network alone and ZoomOut from it, sources --degrade holes:5 and holes:20:
#   forward    the plain path
#   pullback   --partial-source --partial-scale target
# Rule: the service takes the pullback for a source with holes (boundary loops) matched into a
# closed target of about its area on its own if, at each of holes:5, 10 and 20, the pullback's
# ZoomOut mean error on these pairs is not above forward's (holes:10: 3.13 against 3.63, from
# holes_pullback.sh). The test pairs are not run here.
# Outcome (2026-12-25 13:00 UTC): holes:5 ZoomOut 2.02 plain, 2.89 pullback (the rule fails); holes:20
# 9.87 plain, 4.22 pullback. The service keeps partial_source as the request says.
# Usage: eval/experiments/holes_pullback_levels.sh OUT_DIR   (release build)
set -euo pipefail
out=${1:?output directory}
bin=${BIN:-target/release/heatcorr}
mkdir -p "$out"
pairs=(--pairs eval/faust_remeshed_person7_pairs.txt --gt vts --sample 500)
for level in 5 20; do
  for arm in forward pullback; do
    extra=()
    [ "$arm" = pullback ] && extra=(--partial-source --partial-scale target)
    name=validation.holes_$level.$arm
    "$bin" eval "${pairs[@]}" --method network,network-zoomout --degrade "holes:$level" \
      "${extra[@]}" --plot "$out/$name.svg" > "$out/$name.json" 2> "$out/$name.log"
    python3 - "$out/$name.json" "holes:$level $arm" <<'PY'
import json, sys
v = json.load(open(sys.argv[1]))
print(sys.argv[2] + ": " + " / ".join(f'{r["method"]} {r["mean_error_x100"]:.2f}' for r in v["results"]))
PY
  done
done | tee "$out/validation.summary.txt"
