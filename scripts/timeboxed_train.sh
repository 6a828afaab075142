#!/usr/bin/env bash
# Continue a training run inside one command's time limit, on a machine lent for a few minutes
# (a GPU machine, say) or in a session that ends at a fixed time:
#   1. render the training scenes in parallel (skipped when DATA already holds a complete set),
#   2. resume RUN/last.pt (seeded from START the first time) for at most MINUTES of training,
#   3. leave a weights-only float16 copy in OUT_DIR/last.fp16.pt (copy it to RUN/last.pt to go on).
#
#   scripts/timeboxed_train.sh OUT_DIR MINUTES [train flags...]
#
# Environment (defaults in brackets): ITERS, the schedule's length [40000]; PRESET [lite];
# START, the checkpoint a new RUN begins from [checkpoints/lite-synthetic-both-30327.fp16.pt];
# DATA [/tmp/stereo_rcnn_train]; COUNT and SEED of its scenes [1200, 1: the shipped model's training
# set]; RUN [/tmp/stereo_rcnn_run]; WORKERS [all cores]; PYTHON [python3].
# Example on a GPU machine with a 10-minute command limit:
#   scripts/timeboxed_train.sh "$OUT" 7 --device cuda --precision bf16
set -euo pipefail
if [ $# -lt 2 ]; then
    echo "usage: scripts/timeboxed_train.sh OUT_DIR MINUTES [train flags...]" >&2
    exit 2
fi
out=$1 minutes=$2
shift 2
python=${PYTHON:-python3}
data=${DATA:-/tmp/stereo_rcnn_train}
run=${RUN:-/tmp/stereo_rcnn_run}
cd "$(dirname "$0")/.."
export PYTHONPATH="$PWD${PYTHONPATH:+:$PYTHONPATH}"

if ! grep -qs '"complete": true' "$data/synth.json"; then
    "$python" -m stereo_rcnn synth --out "$data" --count "${COUNT:-1200}" --seed "${SEED:-1}" --val-fraction 0 \
        --workers "${WORKERS:-$(nproc)}" --overwrite --no-progress
fi
mkdir -p "$run" "$out"
[ -f "$run/last.pt" ] || cp "${START:-checkpoints/lite-synthetic-both-30327.fp16.pt}" "$run/last.pt"
"$python" -m stereo_rcnn train --data "$data" --preset "${PRESET:-lite}" --out "$run" --resume \
    --iters "${ITERS:-40000}" --time-limit "$minutes" --train-split train --val-every 0 "$@"
"$python" scripts/slim_checkpoint.py "$run/last.pt" "$out/last.fp16.pt"
