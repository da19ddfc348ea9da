#!/usr/bin/env bash
# The default model on degraded sources (docs/RESULTS.md "Degraded sources (issue 33)"): `heatcorr
# eval --degrade` on the 40 FAUST registration test pairs (people 8 and 9, tr_reg_080..099), each
# source degraded, the target clean, for the network alone, ZoomOut from it, and SHOT + ZoomOut
# without the network, at every level of each degradation and once clean:
#   clean, noise:0.25, noise:0.5, noise:1 (normal displacement, std in % of sqrt(area)),
#   holes:5, holes:10, holes:20 (three geodesic disks, % of the area), pose (rotation, scale,
#   translation).
# Nothing is chosen on these figures: they are the measurement the issue asks for, run once.
# Usage: eval/experiments/degradations.sh OUT_DIR   (release build; CACHE=dir reuses the clean
#        targets' preprocessing)
set -euo pipefail
out=${1:?output directory}
bin=${BIN:-target/release/heatcorr}
pairs=eval/faust_registrations_test_pairs.txt
cache=()
[ -n "${CACHE:-}" ] && cache=(--cache "$CACHE")
mkdir -p "$out"
methods=network,network-zoomout,descriptor-zoomout
for d in clean noise:0.25 noise:0.5 noise:1 holes:5 holes:10 holes:20 pose; do
  name=${d/:/_}
  degrade=()
  [ "$d" != clean ] && degrade=(--degrade "$d")
  "$bin" eval --pairs "$pairs" --method "$methods" "${degrade[@]}" "${cache[@]}" \
    --plot "$out/$name.svg" > "$out/$name.json" 2> "$out/$name.log"
  python3 - "$out/$name.json" "$d" <<'PY'
import json, sys
v = json.load(open(sys.argv[1]))
row = " / ".join(f'{r["method"]} {r["mean_error_x100"]:.2f}' for r in v["results"])
removed = (v.get("degradation") or {}).get("mean_removed_area_fraction")
print(f"{sys.argv[2]}: {row}" + (f"; area removed {removed:.3f}" if removed else ""))
PY
done | tee "$out/summary.txt"
