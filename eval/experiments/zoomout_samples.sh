#!/usr/bin/env bash
# ZoomOut on a sample (issue 35; docs/RESULTS.md "ZoomOut on a sample").
#
# Written 2026-12-25 15:22 UTC, before any 90-pair figure of it (a 10-pair look at 1000-3000
# samples, all rounds sampled or the last on every vertex, chose the last-round-on-every-vertex
# form). Amended 15:50 UTC, before any sampled 90-pair figure was read: a unit test on a sphere
# (tests/matching.rs) showed one round on every vertex leaving 12 % of the vertices a neighbour off
# and three none, so the last three rounds run on every vertex; the S = 1000 and 2000 runs made
# with one (unread) were deleted and run again; the S = 0 run does not depend on it and was kept.
# ZoomOut's rounds on S farthest-point samples of each shape (`eval --zoomout-samples S`), the last
# three rounds and the final map on every vertex.
# validation: the shipped default on the 90 validation pairs (remeshed person 7, 500 points a
#    pair), network-zoomout and network-zoomout-select, for S = 0 (every vertex), 1000, 2000, 3000.
# Rule: the default S is the smallest candidate whose mean error on those pairs is within 1 % of
#    S = 0's for both methods (the 1 % of "One refinement default"); if none is, S stays 0. Speed
#    is read from the same runs' per-pair match_ms.
# test: the 40 registration test pairs once, S = 0 against the chosen S (the held-in test errors
#    before and after the change), not used to choose.
# Outcome (16:15 UTC): validation ZoomOut / zoomout-select 1.755 / 1.707 at S = 0, 1.825 / 1.848
#    at 1000, 1.735 / 1.774 at 2000, 1.731 / 1.714 at 3000: S = 3000 (summary.json). Test, once
#    (16:30): 0.881 / 0.940 at S = 0 (the committed models/default/eval/faust_test.json, pair for
#    pair), 0.897 / 0.848 at S = 3000; the network alone 2.074 both.
# partial: the README's partial-source row (20 % of each test source's area cut, --partial-source)
#    again with the default S, once, beside the every-vertex figures it had
#    (eval/experiments/twin10000_continued3/partial20_default6400.test.json); added 17:00 UTC.
# Usage: eval/experiments/zoomout_samples.sh OUT_DIR validation|summary|test [S]|partial
#        (release build; CACHE=dir reuses preprocessed shapes)
set -euo pipefail
out=${1:?output directory}; step=${2:?validation, summary or test}
source "$(dirname "$0")/faust_sets.sh"
export HEATCORR_MODELS_DIR=${HEATCORR_MODELS_DIR:-models}
methods=network-zoomout,network-zoomout-select
case $step in
  validation)
    for s in ${SAMPLES:-0 1000 2000 3000}; do
      "$bin" eval --pairs eval/faust_remeshed_person7_all_pairs.txt --gt vts --sample 500 --model default \
        --method "$methods" --zoomout-samples "$s" "${cache[@]}" \
        > "$out/samples$s.validation90.json" 2> "$out/samples$s.validation90.log"
    done ;;
  summary)
    python3 - "$out" <<'PY'
import json, statistics as st, sys
out = sys.argv[1]
rows, chosen = {}, 0
for s in (0, 1000, 2000, 3000):
    d = json.load(open(f"{out}/samples{s}.validation90.json"))
    rows[s] = {r["method"]: {"mean_error_x100": r["mean_error_x100"],
                             "match_ms_median": st.median(p["match_ms"] for p in r["per_pair"]),
                             "pairs": len(r["per_pair"])} for r in d["results"]}
for s in (1000, 2000, 3000):
    if all(rows[s][m]["mean_error_x100"] <= 1.01 * rows[0][m]["mean_error_x100"] for m in rows[0]):
        chosen = s
        break
summary = {"rule": "smallest S within 1 % of S = 0 for both methods", "chosen": chosen,
           "validation": rows}
json.dump(summary, open(f"{out}/summary.json", "w"), indent=1)
print(json.dumps(summary, indent=1))
PY
    ;;
  partial)
    "$bin" eval --pairs eval/faust_registrations_test_pairs.txt --gt identity --sample 500 --model default \
      --partial 0.2 --partial-scale target --partial-source --method network,$methods "${cache[@]}" \
      > "$out/partial20.test.json" 2> "$out/partial20.test.log" ;;
  test)
    s=${3:?the chosen S}
    for t in 0 "$s"; do
      "$bin" eval --pairs eval/faust_registrations_test_pairs.txt --gt identity --sample 500 --model default \
        --method network,$methods --zoomout-samples "$t" "${cache[@]}" \
        > "$out/samples$t.test.json" 2> "$out/samples$t.test.log"
    done ;;
esac
