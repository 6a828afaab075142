#!/usr/bin/env bash
# Rebuilds the shipped default model (stereo-rcnn-lite-synthetic 2.3.0, service/models/MODEL_CARD.md)
# from the committed weights, on CPU, into WORK_DIR/models/default.onnx, and scores it:
#   1. the card's data sets: the calibration frames (calib_k: 200 of KITTI's camera, seed 5; calib_r: 200
#      drawn cameras, seed 6; merged into calib) and the validation frames (val_v2: 500, seed 2);
#   2. checkpoints/lite-synthetic-cameras-42500.pt exported (WORK_DIR/models/raw.onnx);
#   3. the 3D confidence (pairwise) and the depth intervals fitted on calib (WORK_DIR/models/fitted.onnx), then
#      the backends' accuracy gate on val_v2 recorded in it (WORK_DIR/models/default.onnx);
#   4. predict + evaluate on val_v2: the default KITTI score and --kitti-score detection, with the
#      reliability diagram (WORK_DIR/eval/, to compare with the card's tables).
# Every step is skipped when its output exists, so an interrupted run continues where it stopped.
# service/models/default.onnx is replaced only with INSTALL=1.
# Usage: [INSTALL=1] scripts/build_default_model.sh [WORK_DIR]   (default build/default_model; needs
# `make install-dev`). Training: the card's "Reproducing it".
set -euo pipefail
cd "$(dirname "$0")/.."
W=${1:-build/default_model}
SR=${SR:-.venv/bin/stereo-rcnn}
PY=${PY:-.venv/bin/python}
WEIGHTS=${WEIGHTS:-checkpoints/lite-synthetic-cameras-42500.pt}
THREADS=${THREADS:-2}
RIGS=(--image-scale 0.5 --focal 500:1400 --baseline 0.12:0.6 --camera-height 1.4:1.9
      --size 640x480,752x480,1024x768,1280x720,1280x960,1920x1080,1920x1200)
export OMP_WAIT_POLICY=PASSIVE
mkdir -p "$W/data" "$W/models" "$W/eval"

[ -f "$W/data/calib_k/synth.json" ] || $SR synth --out "$W/data/calib_k" --count 200 --seed 5 --val-fraction 0
[ -f "$W/data/calib_r/synth.json" ] || $SR synth --out "$W/data/calib_r" --count 200 --seed 6 --val-fraction 0 "${RIGS[@]}"
[ -d "$W/data/calib" ] || $PY scripts/merge_datasets.py "$W/data/calib" "$W/data/calib_k:k:1" "$W/data/calib_r:r:1"
[ -f "$W/data/val_v2/synth.json" ] || $SR synth --out "$W/data/val_v2" --count 500 --seed 2 --val-fraction 1.0

[ -f "$W/models/raw.onnx" ] || $SR export --checkpoint "$WEIGHTS" --out "$W/models/raw.onnx" \
    --name stereo-rcnn-lite-synthetic --model-version 2.3.0 --threads "$THREADS"
[ -f "$W/models/fitted.onnx" ] || $SR fit-confidence --model "$W/models/raw.onnx" --data "$W/data/calib" \
    --split train --interactions --out "$W/models/fitted.onnx" --model-version 2.3.0 --threads "$THREADS"
[ -f "$W/models/default.onnx" ] || $SR gate-backends --model "$W/models/fitted.onnx" --data "$W/data/val_v2" \
    --backends openvino-mixed openvino openvino-fp32 --record "$W/models/default.onnx" --threads "$THREADS"

for variant in default detection; do
  flags=()
  [ "$variant" = detection ] && flags=(--kitti-score detection)
  $SR predict --model "$W/models/default.onnx" --data "$W/data/val_v2" --split val --out "$W/eval/pred_$variant" \
      "${flags[@]}"
  $SR evaluate --gt "$W/data/val_v2" --split val --pred "$W/eval/pred_$variant" --json "$W/eval/eval_$variant.json" \
      --reliability "$W/eval/reliability_$variant.png" | tee "$W/eval/eval_$variant.txt"
done

if [ "${INSTALL:-0}" = 1 ]; then
  cp "$W/models/default.onnx" service/models/default.onnx
  echo "installed $W/models/default.onnx as service/models/default.onnx"
fi
