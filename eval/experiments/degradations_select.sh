#!/usr/bin/env bash
# `zoomout-select` (the service's and `match`'s default refinement) on the degraded sources of
# eval/experiments/degradations.sh: the same 40 FAUST registration test pairs, degradations, levels
# and seeds (each degradation is seeded by the pair's name), the default model, one method.
# Nothing is chosen on these figures: they complete the measurement the issue asks for, run once.
# Usage: eval/experiments/degradations_select.sh OUT_DIR   (release build; CACHE=dir reuses the
#        clean targets' preprocessing)
set -euo pipefail
out=${1:?output directory}
bin=${BIN:-target/release/heatcorr}
pairs=eval/faust_registrations_test_pairs.txt
cache=()
[ -n "${CACHE:-}" ] && cache=(--cache "$CACHE")
mkdir -p "$out"
for d in clean noise:0.25 noise:0.5 noise:1 holes:5 holes:10 holes:20 pose; do
  name=${d/:/_}
  degrade=()
  [ "$d" != clean ] && degrade=(--degrade "$d")
  "$bin" eval --pairs "$pairs" --method network-zoomout-select "${degrade[@]}" "${cache[@]}" \
    > "$out/$name.json" 2> "$out/$name.log"
  python3 - "$out/$name.json" "$d" <<'PY'
import json, sys
v = json.load(open(sys.argv[1]))
r = v["results"][0]
print(f'{sys.argv[2]}: {r["method"]} {r["mean_error_x100"]:.2f}')
PY
done | tee "$out/summary.txt"
