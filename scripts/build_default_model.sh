#!/usr/bin/env bash
# Builds the embedded default model (service/models/default.onnx) from nothing, on CPU:
# synthetic data -> lite training (resumable) -> export (+ parity check) -> int8 variant ->
# predict and evaluate on a separate synthetic validation set, with and without alignment -> oracle.
# Every step is skipped when its output exists, so an interrupted run continues where it stopped.
# Usage: scripts/build_default_model.sh [WORK_DIR]   (default /work; needs `make install-dev`)
# This is the from-scratch recipe. The shipped weights (2.1.0, re-exported as 2.1.1) continued a warm start (steps
# in service/models/MODEL_CARD.md); to continue it, copy checkpoints/lite-synthetic-23000.fp16.pt to
# WORK_DIR/runs/lite/last.pt first and set ITERS above 23000.
set -euo pipefail
cd "$(dirname "$0")/.."
W=${1:-/work}
SR=${SR:-.venv/bin/stereo-rcnn}
ITERS=${ITERS:-20000}
PRECISION=${PRECISION:-bf16}
export OMP_WAIT_POLICY=PASSIVE
mkdir -p "$W/data" "$W/runs" "$W/eval"

[ -f "$W/data/train/synth.json" ] || $SR synth --out "$W/data/train" --count 1200 --seed 1 --val-fraction 0
[ -f "$W/data/val/synth.json" ]   || $SR synth --out "$W/data/val" --count 500 --seed 2 --val-fraction 1.0

resume=(); [ -f "$W/runs/lite/last.pt" ] && resume=(--resume)
$SR train --data "$W/data/train" --preset lite --out "$W/runs/lite" --iters "$ITERS" "${resume[@]}" \
    --threads 2 --val-every 0 --checkpoint-every 250 --log-every 10 --precision "$PRECISION"

mkdir -p service/models
$SR export --checkpoint "$W/runs/lite/last.pt" --out service/models/default.onnx --check \
    --name stereo-rcnn-lite-synthetic --model-version 2.1.1 --json "$W/eval/export_fp32.json"
$SR export --checkpoint "$W/runs/lite/last.pt" --out "$W/runs/lite_int8.onnx" --quantize int8 \
    --calibration-data "$W/data/train" --name stereo-rcnn-lite-synthetic-int8 --model-version 1.0.0 \
    --json "$W/eval/export_int8.json"

for variant in align noalign int8; do
  model=service/models/default.onnx; flags=()
  [ "$variant" = noalign ] && flags=(--no-align)
  [ "$variant" = int8 ] && model="$W/runs/lite_int8.onnx"
  $SR predict --model "$model" --data "$W/data/val" --split val --out "$W/eval/pred_$variant" "${flags[@]}"
  $SR evaluate --gt "$W/data/val" --split val --pred "$W/eval/pred_$variant" --json "$W/eval/eval_$variant.json" \
      | tee "$W/eval/eval_$variant.txt"
done
$SR oracle --data "$W/data/val" --split val --depth-offset 3 --json "$W/eval/oracle.json" | tee "$W/eval/oracle.txt"
