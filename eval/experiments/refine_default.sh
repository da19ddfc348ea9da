#!/usr/bin/env bash
# One refinement default for `match` and the service (docs/RESULTS.md "One refinement default").
#
# Written 2026-12-24, after the figures it reads had been in docs/RESULTS.md ("A fourth stage"):
# the 90 validation pairs (remeshed person 7, eval/faust_remeshed_person7_all_pairs.txt, 500 points a
# pair) with the shipped default, all three refinements in one `eval` run, so their accuracy and
# their matching times (eval's per-pair match_ms, preprocessed shapes) come from the same machine and
# run. Rule: accuracy first, the lowest mean error on those pairs; a faster refinement replaces it
# only if its mean error is within 1 % of it. Nothing is read from the test pairs.
#
# It summarises that run (eval/experiments/twin10000_continued3/...validation90.json) into
# OUT/summary.json. Outcome: zoomout 2.8 % above zoomout-select in mean error, so zoomout-select.
# Usage: eval/experiments/refine_default.sh OUT_DIR
set -euo pipefail
out=${1:?output directory}; mkdir -p "$out"
python3 - "$out/summary.json" <<'PY'
import json, statistics as st, sys
src = "eval/experiments/twin10000_continued3/twin_w10000_continued6400.validation90.json"
d = json.load(open(src))
rows = {}
for r in d["results"]:
    pp = r["per_pair"]
    ms = [p["match_ms"] for p in pp]
    err = [p["mean_error_x100"] for p in pp]
    rows[r["method"]] = {
        "pairs": len(pp),
        "mean_error_x100": r["mean_error_x100"],
        "median_pair_error_x100": st.median(err),
        "worst_pair_error_x100": max(err),
        "pairs_over_5": sum(e > 5 for e in err),
        "flip_rate": r["flip_rate"],
        "match_ms_median": st.median(ms),
        "match_ms_mean": st.mean(ms),
    }
z, s = rows["network-zoomout"], rows["network-zoomout-select"]
zp = [p["mean_error_x100"] for r in d["results"] if r["method"] == "network-zoomout" for p in r["per_pair"]]
sp = [p["mean_error_x100"] for r in d["results"] if r["method"] == "network-zoomout-select" for p in r["per_pair"]]
summary = {
    "source": src, "model": d["model"], "sample": d["sample"], "threads": d["threads"],
    "methods": rows,
    "select_vs_zoomout": {
        "better_pairs": sum(b < a - 1e-9 for a, b in zip(zp, sp)),
        "worse_pairs": sum(b > a + 1e-9 for a, b in zip(zp, sp)),
        "largest_gain": max(a - b for a, b in zip(zp, sp)),
        "largest_loss": max(b - a for a, b in zip(zp, sp)),
        "mean_error_ratio": z["mean_error_x100"] / s["mean_error_x100"],
        "match_time_ratio": s["match_ms_median"] / z["match_ms_median"],
    },
}
json.dump(summary, open(sys.argv[1], "w"), indent=1)
print(json.dumps(summary, indent=1))
PY
