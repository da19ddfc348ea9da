#!/usr/bin/env bash
# Issue 35's table, measured side by side in one run, into one JSON (docs/RESULTS.md "Against the
# peers, side by side"):
#   eigen           `bench eigen` (one thread, then two) and scipy's `eigsh` (one thread, then the
#                   BLAS default) on the same stiffness and mass matrices (FAUST tr_reg_000,
#                   written by `preprocess --export-mm`), k = 150
#   pair_zoomout    `match A B --refine zoomout` cold from the two OFF files (FAUST 080 -> 090)
#                   against pyFM's WKS + ZoomOut pipeline (eval/perf/pyfm_pair.py, PyPI pyfmaps)
#   pair_none       `match A B --refine none`, cold
#   preprocess_50k  `bench preprocess --sizes 50000` (the whole mesh, no simplification)
#   eigen_blocks    `bench eigen --block B`, one thread, for B = 1, 2, 8 (4 is the default, above)
#   baseline        with BASELINE=path/to/an/older/heatcorr: its `match` rows and `bench preprocess`
#                   in the same run, for a before-and-after
# with the machine and the commit. Python packages: PYTHON (default python3) needs numpy and scipy,
# PYFM_PYTHON (default $PYTHON) also pyfmaps 1.3.1 (`pip install pyfmaps==1.3.1`).
# Usage: eval/perf/peers.sh OUT.json   (release build: cargo build --release; ../shared/data needed)
set -euo pipefail
out=${1:?output JSON}
bin=$(realpath "${BIN:-target/release/heatcorr}")
faust=${FAUST:-../shared/data/faust/registrations}
python=${PYTHON:-python3}
pyfm_python=${PYFM_PYTHON:-$python}
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT
export HEATCORR_MODELS_DIR=${HEATCORR_MODELS_DIR:-models}
here=$(dirname "$0")
"$bin" preprocess "$faust/tr_reg_000.off" --export-mm "$tmp/mm" > /dev/null
RAYON_NUM_THREADS=1 "$bin" bench eigen "$tmp/mm" --repeat 5 > "$tmp/eigen1.json"
"$bin" bench eigen "$tmp/mm" --repeat 5 --parallel > "$tmp/eigen2.json"
OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 "$python" "$here/scipy_eigsh.py" "$tmp/mm" 150 5 > "$tmp/scipy1.json"
"$python" "$here/scipy_eigsh.py" "$tmp/mm" 150 5 > "$tmp/scipy2.json"
for b in 1 2 8; do
  RAYON_NUM_THREADS=1 "$bin" bench eigen "$tmp/mm" --repeat 5 --block "$b" > "$tmp/eigen_block$b.json"
done
"$bin" bench preprocess --sizes 50000 --repeat 3 --mesh "$faust/tr_reg_000.off" > "$tmp/preprocess.json"
baseline=${BASELINE:+$(realpath "$BASELINE")}
if [ -n "$baseline" ]; then
  "$baseline" bench preprocess --sizes 50000 --repeat 3 --mesh "$faust/tr_reg_000.off" > "$tmp/baseline_preprocess.json"
fi
"$python" - "$bin" "$tmp" "$faust" "$out" "$pyfm_python" "$here/pyfm_pair.py" "$baseline" "$here/.." <<'PY'
import json, os, statistics, subprocess, sys, time
bin, tmp, faust, out, pyfm_python, pyfm_pair, baseline, evaldir = sys.argv[1:9]
sys.path.insert(0, evaldir)
from machine import machine, commit

def timed(args, runs):
    """Whole-process wall seconds of `runs` runs after one warm-up."""
    subprocess.run(args, check=True, capture_output=True)
    walls = []
    for _ in range(runs):
        t = time.perf_counter()
        subprocess.run(args, check=True, capture_output=True)
        walls.append(time.perf_counter() - t)
    shown = ["heatcorr" if a == bin else "baseline heatcorr" if a == baseline
             else os.path.basename(a) for a in args]
    return {"command": " ".join(shown), "runs": runs, "median_s": statistics.median(walls),
            "min_s": min(walls), "max_s": max(walls)}

load = lambda name: json.load(open(f"{tmp}/{name}.json"))
a, b = f"{faust}/tr_reg_080.off", f"{faust}/tr_reg_090.off"
ours = timed([bin, "match", a, b, "--refine", "zoomout", "--out", f"{tmp}/ours.txt"], 5)
peer = timed([pyfm_python, pyfm_pair, a, b, f"{tmp}/pyfm.txt"], 3)
truth_hits = lambda f: sum(int(l) == i for i, l in enumerate(open(f))) / 6890
result = {
    "machine": machine(),
    "commit": commit(),
    "eigen": {"heatcorr_1_thread": load("eigen1"), "heatcorr_2_threads": load("eigen2"),
              "scipy_1_thread": load("scipy1"), "scipy_default_threads": load("scipy2")},
    "pair_zoomout": {"heatcorr": ours, "pyfm": peer,
                     # FAUST registrations share their vertex order: vertex i -> i is the truth
                     "exact_vertices": {"heatcorr": truth_hits(f"{tmp}/ours.txt"),
                                        "pyfm": truth_hits(f"{tmp}/pyfm.txt")}},
    "pair_none": timed([bin, "match", a, b, "--refine", "none"], 5),
    "preprocess": load("preprocess"),
    "eigen_blocks": {f"block_{b}": load(f"eigen_block{b}") for b in (1, 2, 8)},
}
if baseline:
    result["baseline"] = {
        "pair_zoomout": timed([baseline, "match", a, b, "--refine", "zoomout", "--out", f"{tmp}/base.txt"], 5),
        "pair_none": timed([baseline, "match", a, b, "--refine", "none"], 5),
        "preprocess": load("baseline_preprocess"),
    }
    result["baseline"]["exact_vertices"] = truth_hits(f"{tmp}/base.txt")
e = result["eigen"]
result["ratios"] = {
    "eigen_scipy_over_heatcorr_1_thread": e["scipy_1_thread"]["median_ms"] / e["heatcorr_1_thread"]["median_ms"],
    "eigen_scipy_over_heatcorr_2_threads": e["scipy_default_threads"]["median_ms"] / e["heatcorr_2_threads"]["median_ms"],
    "pair_pyfm_over_heatcorr": peer["median_s"] / ours["median_s"],
}
json.dump(result, open(out, "w"), indent=1)
print(json.dumps({k: result[k] for k in ("machine", "ratios")} | {
    "pair_zoomout_s": {"heatcorr": ours["median_s"], "pyfm": peer["median_s"]},
    "pair_none_s": result["pair_none"]["median_s"]}, indent=1))
PY
