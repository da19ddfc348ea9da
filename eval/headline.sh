#!/usr/bin/env bash
# Re-measure the README's timing figures on this machine, in one command, into one JSON
# (docs/RESULTS.md "The headline timings, re-measured"):
#   match_shapes        `match` on two shapes written by `preprocess --out` (the default model's
#                       features kept), FAUST 080 -> 090, --refine none: whole-process wall, 11 runs
#   match_shapes_no_features  the same with shapes written with --no-features (the network runs)
#   match_cold          `match` from the two OFF files, --refine none, 7 runs
#   train_step          `bench train-step --batch-norm` (its JSON, faer's product GFLOP/s included)
#   preprocess          `bench preprocess` (FAUST tr_reg_000 and generated 5k-50k meshes; its JSON)
# with the machine (CPU model, cores, memory, the instruction set) and the commit. Every figure is
# the script's own measurement; nothing is copied from elsewhere.
# Usage: eval/headline.sh OUT.json   (release build: cargo build --release; ../shared/data needed)
set -euo pipefail
out=${1:?output JSON}
bin=$(realpath "${BIN:-target/release/heatcorr}")
faust=${FAUST:-../shared/data/faust/registrations}
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT
export HEATCORR_MODELS_DIR=${HEATCORR_MODELS_DIR:-models}
"$bin" preprocess "$faust/tr_reg_080.off" --out "$tmp/a.shape" > /dev/null
"$bin" preprocess "$faust/tr_reg_090.off" --out "$tmp/b.shape" > /dev/null
"$bin" preprocess "$faust/tr_reg_080.off" --out "$tmp/a0.shape" --no-features > /dev/null
"$bin" preprocess "$faust/tr_reg_090.off" --out "$tmp/b0.shape" --no-features > /dev/null
"$bin" bench train-step --batch-norm > "$tmp/train_step.json"
"$bin" bench preprocess > "$tmp/preprocess.json"
python3 - "$bin" "$tmp" "$faust" "$out" "$(dirname "$0")" <<'EOF'
import hashlib, json, os, statistics, subprocess, sys, time
bin, tmp, faust, out, here = sys.argv[1:6]
sys.path.insert(0, here)
from machine import machine, commit

def timed(args, runs):
    """Whole-process wall seconds of `runs` runs (after one warm-up) and the map's digest."""
    subprocess.run(args, check=True, capture_output=True)
    walls, maps = [], set()
    for _ in range(runs):
        t = time.perf_counter()
        r = subprocess.run(args, check=True, capture_output=True)
        walls.append(time.perf_counter() - t)
        maps.add(hashlib.sha256(r.stdout).hexdigest())
    shown = ["heatcorr" if a == bin else os.path.basename(a) if a.startswith(tmp) else a for a in args]
    return {"command": " ".join(shown),
            "runs": runs, "median_s": statistics.median(walls), "min_s": min(walls),
            "max_s": max(walls), "map_sha256": sorted(maps)}

match = lambda a, b: [bin, "match", a, b, "--refine", "none"]
result = {
    "machine": machine(),
    "commit": commit(),
    "match_shapes": timed(match(f"{tmp}/a.shape", f"{tmp}/b.shape"), 11),
    "match_shapes_no_features": timed(match(f"{tmp}/a0.shape", f"{tmp}/b0.shape"), 11),
    "match_cold": timed(match(f"{faust}/tr_reg_080.off", f"{faust}/tr_reg_090.off"), 7),
    "train_step": json.load(open(f"{tmp}/train_step.json")),
    "preprocess": json.load(open(f"{tmp}/preprocess.json")),
}
kinds = ("match_shapes", "match_shapes_no_features", "match_cold")
result["one_map_every_run_and_way"] = len({d for k in kinds for d in result[k]["map_sha256"]}) == 1
json.dump(result, open(out, "w"), indent=1)
summary = {k: result[k] for k in ("machine", "one_map_every_run_and_way") + kinds}
summary["train_step_median_s"] = result["train_step"]["step_s_median"]
summary["matmul_gflops_faer"] = result["train_step"]["matmul_gflops_faer"]
print(json.dumps(summary, indent=1))
EOF
