#!/usr/bin/env bash
# The paper's experiment (Aygun et al. 2020, sec. 5): fixed diffusion time vs heat decay vs the
# geodesic-matrix loss, on the same data, iteration budget, seed and network as the shipped model.
# Usage: eval/experiments/heat_decay.sh OUT_DIR [ARM...]   (arms: fixed01 fixed001 decay geodesic)
# Needs a release build (cargo build --release) and ../shared/data/faust; CACHE=dir reuses
# preprocessed shapes. The decay arm is the shipped model's run (models/default/CARD.md).
set -euo pipefail
out=${1:?output directory}; shift
arms=${*:-fixed01 fixed001 geodesic decay}
iters=${ITERS:-800}
source "$(dirname "$0")/faust_sets.sh"
common=(--data "${train_set[@]}" --validate "${val_set[@]}" --iterations "$iters" --vertices 1500
        --batch-norm --seed 1 --lr 1e-3 --fmap-k 120 --checkpoint-every 0 "${cache[@]}")
for arm in $arms; do
  case $arm in
    fixed01)  args=(--schedule 0:0.01) ;;
    fixed001) args=(--schedule 0:0.001) ;;
    decay)    args=(--schedule "0:0.01,$((iters / 2)):0.001") ;;
    geodesic) args=(--loss geodesic --geodesic-pool 2000 --schedule 0:0.01) ;;
    *) echo "unknown arm $arm" >&2; exit 2 ;;
  esac
  if [ ! -f "$out/$arm/model.safetensors" ]; then
    "$bin" train "${common[@]}" "${args[@]}" --out "$out/$arm" > "$out/$arm.train.log" 2>&1
  fi
  "$bin" eval --pairs eval/faust_registrations_test_pairs.txt --gt identity --sample 500 \
    --model "$out/$arm" "${cache[@]}" --plot "$out/$arm.svg" > "$out/$arm.eval.json" 2> "$out/$arm.eval.log"
done
