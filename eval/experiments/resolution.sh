#!/usr/bin/env bash
# The default model on remeshed sources (docs/RESULTS.md "Degraded sources (issue 33)", "Resolution"):
# `heatcorr eval --degrade KIND:LEVEL` on the 40 FAUST registration test pairs, each source remeshed
# (`mesh::remesh` through `eval::degrade`): isotropically to 5k, 15k and 2k vertices
# (`resolution:N`), to 5k with the vertex density 10 times higher at one end of the body than at the
# other (`uneven:5000`), and the isotropic 5k with 5 % of its vertices moved to make caps and needles
# (`caps:5`); the target clean. The network alone, ZoomOut from it, the default refinement
# (zoomout-select) and SHOT + ZoomOut without the network (METHODS=... for others). Then
# `resolution:50000` on every eighth pair only (PAIRS50K=8: 5 pairs; 0 skips it), for its cost per
# pair. Every run is timed by /usr/bin/time -v (NAME.time). Nothing is chosen on these figures: they
# are the measurement the issue asks for.
# Usage: eval/experiments/resolution.sh OUT_DIR   (release build; CACHE=dir reuses the clean
#        targets' preprocessing; LEVELS="resolution:5000 ..." runs those levels instead)
set -euo pipefail
out=${1:?output directory}
bin=${BIN:-target/release/heatcorr}
pairs=eval/faust_registrations_test_pairs.txt
cache=()
[ -n "${CACHE:-}" ] && cache=(--cache "$CACHE")
mkdir -p "$out"
methods=${METHODS:-network,network-zoomout,zoomout-select,descriptor-zoomout}
levels=${LEVELS:-resolution:5000 resolution:15000 uneven:5000 caps:5 resolution:2000}
every=${PAIRS50K:-8}

# run LEVEL PAIRS_FILE NAME: one eval, its JSON, log, curves and time, and a summary line
run() {
  /usr/bin/time -v -o "$out/$3.time" "$bin" eval --pairs "$2" --method "$methods" \
    --degrade "$1" "${cache[@]}" --plot "$out/$3.svg" > "$out/$3.json" 2> "$out/$3.log"
  python3 - "$out/$3.json" "$out/$3.time" "$1" <<'PY'
import json, sys
v = json.load(open(sys.argv[1]))
d = v["degradation"]
wall = [l.split(": ", 1)[1].strip() for l in open(sys.argv[2]) if "Elapsed (wall clock)" in l][0]
pairs = v["results"][0]["pairs"]
row = " / ".join(f'{r["method"]} {r["mean_error_x100"]:.2f}' for r in v["results"])
print(f'{sys.argv[3]} ({pairs} pairs): {row}; source vertices {d["mean_source_vertices"]:.0f}, '
      f'snap {d["mean_snap_distance_x100"]:.3f}, truth map {d["mean_truth_map_error_x100"]:.3f}, '
      f'robust Laplacian {d["sources_on_robust_laplacian"]}, degrade {d["mean_degrade_ms"]:.0f} ms, '
      f'source preprocessing {d["mean_source_preprocess_ms"]:.0f} ms a pair; wall {wall}')
PY
}

for level in $levels; do
  run "$level" "$pairs" "${level/:/_}"
done | tee -a "$out/summary.txt"
if [ "$every" -gt 0 ]; then
  grep -v '^#' "$pairs" | awk -v k="$every" 'NF && (n++ % k) == 0' > "$out/pairs_50k.txt"
  run resolution:50000 "$out/pairs_50k.txt" resolution_50000 | tee -a "$out/summary.txt"
fi
