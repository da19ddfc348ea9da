#!/usr/bin/env bash
# The default model on sources with topological noise (docs/RESULTS.md "Degraded sources (issue
# 33)"): `heatcorr eval --degrade topology:P` on the 40 FAUST registration test pairs, each source's
# surfaces within P % of sqrt(area) in space and more than 0.15 sqrt(area) apart along the surface
# welded together (`mesh::glue`: a hand on a hip, arms along the body), the target clean; the
# network alone, ZoomOut from it and SHOT + ZoomOut without the network (METHODS=... for others), at
# P = 1, 2, 4. Nothing is chosen on these figures: they are the measurement the issue asks for.
# Usage: eval/experiments/topology.sh OUT_DIR   (release build; CACHE=dir reuses the clean targets'
#        preprocessing)
set -euo pipefail
out=${1:?output directory}
bin=${BIN:-target/release/heatcorr}
pairs=eval/faust_registrations_test_pairs.txt
cache=()
[ -n "${CACHE:-}" ] && cache=(--cache "$CACHE")
mkdir -p "$out"
methods=${METHODS:-network,network-zoomout,descriptor-zoomout}
for level in 1 2 4; do
  name=topology_$level
  "$bin" eval --pairs "$pairs" --method "$methods" --degrade "topology:$level" "${cache[@]}" \
    --plot "$out/$name.svg" > "$out/$name.json" 2> "$out/$name.log"
  python3 - "$out/$name.json" "topology:$level" <<'PY'
import json, sys
v = json.load(open(sys.argv[1]))
row = " / ".join(f'{r["method"]} {r["mean_error_x100"]:.2f}' for r in v["results"])
lost = v["degradation"]["mean_vertex_loss_fraction"]
print(f"{sys.argv[2]}: {row}; vertices welded {lost:.4f}")
PY
done | tee "$out/summary.txt"
