#!/usr/bin/env bash
# Training through the orientation-aware solve (`train --fmap-orientation W`, the solve of
# `match --fmap-orientation` differentiated through its adjoint), docs/RESULTS.md "Orientation in the solve".
#
# Arms (written before any of them was trained or evaluated):
#   scratch   the shipped model's run (data, network, seed, schedule, 800 iterations, --orientation
#             1000) plus --fmap-orientation 100 (the inference weight chosen on validation earlier).
#   finetune  the shipped model's weights (--init models/default), --orientation 1000,
#             --fmap-orientation 100, 400 iterations at the schedule's last t (0.001).
# Each model is evaluated with the solve it was trained with (--fmap-orientation 100).
# Rule: an arm may replace the shipped default only if, on the validation pairs (remeshed person 7),
# it beats the default as it ships (plain solve: 16.67 alone, 2.84 with zoomout-select) both alone and
# with zoomout-select; of those, the lowest error alone wins. The test pairs are run once, for the
# winner only.
# Usage: eval/experiments/fmap_orientation_training.sh OUT_DIR scratch|finetune [test]
#        (release build; CACHE=dir reuses preprocessed shapes)
set -euo pipefail
out=${1:?output directory}; arm=${2:?arm}; split=${3:-validation}
source "$(dirname "$0")/faust_sets.sh"
model="$out/$arm"
case $arm in
  scratch) args=(--iterations 800 --seed 1 --schedule 0:0.01,400:0.001) ;;
  finetune) args=(--iterations 400 --seed 1 --schedule 0:0.001 --init models/default) ;;
  *) echo "unknown arm $arm" >&2; exit 2 ;;
esac
if [ ! -f "$model/model.safetensors" ]; then
  "$bin" train --data "${train_set[@]}" --validate "${val_set[@]}" --vertices 1500 --batch-norm \
    --lr 1e-3 --fmap-k 120 --checkpoint-every 0 --orientation 1000 --fmap-orientation 100 \
    "${args[@]}" "${cache[@]}" --out "$model" > "$out/$arm.train.log" 2>&1
fi
methods=network,network-zoomout,network-zoomout-select
case $split in
  validation) "$bin" eval --pairs eval/faust_remeshed_person7_pairs.txt --gt vts --sample 500 --model "$model" \
      --fmap-orientation 100 --method "$methods" "${cache[@]}" > "$out/$arm.validation.json" 2> "$out/$arm.validation.log" ;;
  test) "$bin" eval --pairs eval/faust_registrations_test_pairs.txt --gt identity --sample 500 --model "$model" \
      --fmap-orientation 100 --method "$methods" "${cache[@]}" --plot "$out/$arm.test.svg" > "$out/$arm.test.json" 2> "$out/$arm.test.log" ;;
esac
