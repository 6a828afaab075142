#!/usr/bin/env bash
# Rebuilds the shipped default model (stereo-rcnn-lite-synthetic 2.2.2, service/models/MODEL_CARD.md)
# from the committed weights, on CPU, into WORK_DIR/models/default.onnx, and scores it:
#   1. the card's data sets: train_v2 (1,200 frames, seed 1) and val_v2 (500 frames, seed 2);
#   2. 2.2.0: checkpoints/lite-synthetic-both-30327.fp16.pt exported with --check
#      (WORK_DIR/models/default-2.2.0.onnx);
#   3. 2.2.2: the 3D confidence fitted on train_v2 (`fit-confidence`, WORK_DIR/models/default.onnx);
#   4. predict + evaluate on val_v2: the default KITTI score, --kitti-score detection, --no-align
#      (WORK_DIR/eval/eval_<variant>.txt, to compare with the card's first table).
# The committed weights are the float16 copy of the run's float32 step 30,327, so the rebuilt graph
# matches the shipped one to float16 rounding, not byte for byte.
# Every step is skipped when its output exists, so an interrupted run continues where it stopped.
# service/models/default.onnx is replaced only with INSTALL=1.
# Usage: [INSTALL=1] scripts/build_default_model.sh [WORK_DIR]   (default build/default_model; needs
# `make install-dev`). Training from scratch: the card's "How it was made" and "2.2.0: how it was made".
set -euo pipefail
cd "$(dirname "$0")/.."
W=${1:-build/default_model}
SR=${SR:-.venv/bin/stereo-rcnn}
WEIGHTS=${WEIGHTS:-checkpoints/lite-synthetic-both-30327.fp16.pt}
THREADS=${THREADS:-2}
export OMP_WAIT_POLICY=PASSIVE
mkdir -p "$W/data" "$W/models" "$W/eval"

[ -f "$W/data/train_v2/synth.json" ] || $SR synth --out "$W/data/train_v2" --count 1200 --seed 1 --val-fraction 0
[ -f "$W/data/val_v2/synth.json" ]   || $SR synth --out "$W/data/val_v2" --count 500 --seed 2 --val-fraction 1.0

# --check compares onnxruntime with PyTorch on the same (float16-derived) weights; its 1e-4 score tolerance
# can be missed by a hair on another CPU (seen: keypoint_score off by 1.01e-4 on one pair), so a failed check
# is reported, not fatal: the scores of step 4 are the measure of the rebuilt model.
if [ ! -f "$W/models/default-2.2.0.onnx" ]; then
  $SR export --checkpoint "$WEIGHTS" --out "$W/models/default-2.2.0.onnx" --check --name stereo-rcnn-lite-synthetic \
      --model-version 2.2.0 --threads "$THREADS" --json "$W/eval/export.json" \
    || echo "warning: export --check found differences over its tolerance: $W/eval/export.json" >&2
fi
[ -f "$W/models/default.onnx" ] || $SR fit-confidence --model "$W/models/default-2.2.0.onnx" \
    --data "$W/data/train_v2" --split train --out "$W/models/default.onnx" --model-version 2.2.2 --threads "$THREADS"

for variant in default detection noalign; do
  flags=()
  [ "$variant" = detection ] && flags=(--kitti-score detection)
  [ "$variant" = noalign ] && flags=(--no-align)
  $SR predict --model "$W/models/default.onnx" --data "$W/data/val_v2" --split val --out "$W/eval/pred_$variant" \
      "${flags[@]}"
  $SR evaluate --gt "$W/data/val_v2" --split val --pred "$W/eval/pred_$variant" --json "$W/eval/eval_$variant.json" \
      | tee "$W/eval/eval_$variant.txt"
done

if [ "${INSTALL:-0}" = 1 ]; then
  cp "$W/models/default.onnx" service/models/default.onnx
  echo "installed $W/models/default.onnx as service/models/default.onnx"
fi
