#!/usr/bin/env bash
# Sources with holes solved as a part of the target (docs/RESULTS.md "Degraded sources (issue 33)").
#
# Written 2026-12-25 07:25 UTC, before either arm below was run on any pair.
#
# Question: do sources with holes (three geodesic disks, 10 % of the area: --degrade holes:10) match
# better with the partial-source handling that helped cut sources (the pullback solve,
# --partial-source, with the source preprocessed at the target's scale, --partial-scale target)?
# Arms, on the validation pairs (FAUST remeshed 5k, person 7, --gt vts, 500 points a pair), the
# default model, the network alone and ZoomOut from it:
#   forward    as the service does today
#   pullback   --partial-source --partial-scale target
# Rule: the pullback is the better path for holed sources if its ZoomOut mean error is at least 5 %
# below forward's on these 10 pairs; then, and only then, the 40 test pairs (registrations
# 080-099) are run once with both arms, to report. Nothing else is chosen here.
# Outcome (2026-12-25 07:36 UTC): validation ZoomOut 3.63 -> 3.13 (13.8 % lower: the rule holds);
# test (run once) network / ZoomOut: forward 7.20 / 2.64, pullback 4.67 / 2.19 (clean 2.09 / 0.87).
# Usage: eval/experiments/holes_pullback.sh OUT_DIR validation|test   (release build)
set -euo pipefail
out=${1:?output directory}; split=${2:?validation or test}
bin=${BIN:-target/release/heatcorr}
mkdir -p "$out"
case "$split" in
  validation) pairs=(--pairs eval/faust_remeshed_person7_pairs.txt --gt vts --sample 500) ;;
  test) pairs=(--pairs eval/faust_registrations_test_pairs.txt) ;;
  *) echo "validation or test" >&2; exit 2 ;;
esac
for arm in forward pullback; do
  extra=()
  [ "$arm" = pullback ] && extra=(--partial-source --partial-scale target)
  "$bin" eval "${pairs[@]}" --method network,network-zoomout --degrade holes:10 "${extra[@]}" \
    --plot "$out/$split.$arm.svg" > "$out/$split.$arm.json" 2> "$out/$split.$arm.log"
  python3 - "$out/$split.$arm.json" "$split $arm" <<'PY'
import json, sys
v = json.load(open(sys.argv[1]))
print(sys.argv[2] + ": " + " / ".join(f'{r["method"]} {r["mean_error_x100"]:.2f}' for r in v["results"]))
PY
done | tee "$out/$split.summary.txt"
