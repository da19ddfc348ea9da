#!/usr/bin/env bash
# Badly shaped meshes through the eigensolve before and after the escalation (docs/RESULTS.md
# "Badly shaped meshes"): FAUST tr_reg_000, 011, 022 resampled non-uniformly at five severity
# levels, two seeds each (mesh::generate::badly_shaped), one JSON line a mesh.
# Usage: eval/experiments/bad_meshes.sh OUT_DIR [SHAPES SEEDS]   (DATA=../shared/data by default)
set -euo pipefail
out=${1:?output directory}; shapes=${2:-3}; seeds=${3:-2}
data=${DATA:-../shared/data}
mkdir -p "$out"
cargo build --example bad_meshes
"${CARGO_TARGET_DIR:-target}"/debug/examples/bad_meshes "$data" "$shapes" "$seeds" > "$out/faust.jsonl" 2> "$out/faust.log"
