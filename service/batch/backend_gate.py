"""The accuracy gate of the inference backends: what ``stereo-rcnn gate-backends`` runs.

Every backend runs the whole pipeline (:func:`service.batch.predict.predict_folder`, alignment on)
over the same labelled frames as ``onnxruntime`` (float32, the reference), and ``evaluate``'s code
scores each (Car, R40). The cells compared are those of the model card's table: AP_2d@0.7,
AP_3d@0.5 and AP_3d@0.7, easy / moderate / hard. A backend passes when none of its nine cells is
worse than the reference's by more than :data:`TOLERANCE_POINTS`.

The result can be recorded in a copy of the model file (metadata ``stereo_rcnn.backend_gate``):
``--backend auto`` considers a reduced-precision backend only where it passed there
(:mod:`service.inference.backends.auto`). Run it on frames that say something about the model's
use (its validation set): the gate measures arithmetic, not a fit, so nothing is tuned on them.
"""

from __future__ import annotations

import json
import tempfile
from pathlib import Path

from geometry.eval.kitti_eval import evaluate_folders
from geometry.kitti.dataset import KittiFolder, select_frames
from service.batch.predict import predict_folder
from service.inference.backends.auto import GATE_META_KEY, REFERENCE
from service.inference.backends.onnx_meta import model_metadata, with_metadata

TOLERANCE_POINTS = 0.5
CELLS = ("2d@0.7", "3d@0.5", "3d@0.7")
DIFFICULTIES = ("easy", "moderate", "hard")


def gate_backends(model: str | Path, data: str | Path, backends: list[str], *, split: str = "val",
                  limit: int | None = None, threads: int = 2, progress: bool = True) -> dict:
    """{"reference", "frames", "tolerance_points", "ap": {backend: {cell: [e, m, h]}},
    "backends": {backend: {"passed", "worst_drop", "drops"}}} for ``backends`` against the reference."""
    names = [REFERENCE] + [b for b in backends if b != REFERENCE]
    ids = select_frames(KittiFolder(data), split, limit)
    ap = {}
    with tempfile.TemporaryDirectory(prefix="backend_gate_") as tmp:
        listing = Path(tmp) / "frames.txt"  # the frames run, as the split evaluate scores
        listing.write_text("".join(f + "\n" for f in ids))
        for name in names:
            out = Path(tmp) / name
            predict_folder(model, data, out, split=split, limit=limit, backend=name, threads=threads,
                           progress=progress)
            car = evaluate_folders(data, out, split=str(listing))["Car"]["R40"]
            ap[name] = {cell: [round(float(v), 2) for v in car[cell]] for cell in CELLS}
    result = {}
    for name in names[1:]:
        drops = {f"{cell} {level}": round(ap[REFERENCE][cell][i] - ap[name][cell][i], 2)
                 for cell in CELLS for i, level in enumerate(DIFFICULTIES)}
        worst = max(drops.values())
        result[name] = {"passed": worst <= TOLERANCE_POINTS, "worst_drop": worst, "drops": drops}
    return {"reference": REFERENCE, "frames": len(ids), "tolerance_points": TOLERANCE_POINTS, "ap": ap,
            "backends": result}


def write_model_with_gate(model: str | Path, out: str | Path, gate: dict) -> None:
    """A copy of ``model`` whose metadata records ``gate`` (the result of :func:`gate_backends`)."""
    data = Path(model).read_bytes()
    model_metadata(data, Path(model))  # refuses a file that is not an ONNX model
    Path(out).write_bytes(with_metadata(data, {GATE_META_KEY: json.dumps(gate, sort_keys=True)}))
