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
python3 - "$bin" "$tmp" "$faust" "$out" <<'EOF'
import hashlib, json, os, platform, statistics, subprocess, sys, time
bin, tmp, faust, out = sys.argv[1:5]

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

def lscpu():
    info = {}
    for line in subprocess.run(["lscpu"], capture_output=True, text=True).stdout.splitlines():
        k, _, v = line.partition(":")
        info[k.strip()] = v.strip()
    return info

cpu = lscpu()
flags = cpu.get("Flags", "").split()
mem_kb = next(int(l.split()[1]) for l in open("/proc/meminfo") if l.startswith("MemTotal"))
commit = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True).stdout.strip()
match = lambda a, b: [bin, "match", a, b, "--refine", "none"]
result = {
    "machine": {"cpu": cpu.get("Model name"), "cpu_family": cpu.get("CPU family"),
                "cpu_model": cpu.get("Model"), "cores": os.cpu_count(),
                "memory_gib": round(mem_kb / 2**20, 1), "arch": platform.machine(),
                "avx512f": "avx512f" in flags, "amx_tile": "amx_tile" in flags},
    "commit": commit,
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
