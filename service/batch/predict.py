"""The /detect pipeline over a KITTI-layout folder: what ``stereo-rcnn predict --model MODEL.onnx`` runs.

For each frame of the split, the files of :func:`geometry.kitti.predictions.write_prediction`:
``OUT/NNNNNN.txt`` (KITTI result lines, 16 fields; an empty file when nothing is found, so
evaluators count the frame) and ``OUT/NNNNNN.json`` (the /detect result document of
docs/SERVICE.md, plus ``frame_id``). Images are read with the same OpenCV flags and converted by the
same :func:`geometry.kitti.dataset.to_rgb8` as uploads, and the same
:class:`service.inference.detector.Detector` runs them, so ``stereo-rcnn evaluate`` scores an
exported model exactly as it is served.
"""

from __future__ import annotations

from collections.abc import Collection
from pathlib import Path
from typing import Any

from tqdm import tqdm

from geometry.kitti.dataset import KittiFolder, select_frames
from geometry.kitti.predictions import write_prediction
from geometry.kitti.records import DEFAULT_KITTI_SCORE
from service.inference.backends import DEFAULT_BACKEND
from service.inference.detector import Detector
from service.inference.results import result_document, result_kitti_text

DEFAULT_THREADS = 2  # onnxruntime intra-op threads of the one session


def frame_outputs(detector: Detector, left, right, stereo, *, align: bool, score_threshold: float | None,
                  kitti_score: str = DEFAULT_KITTI_SCORE) -> tuple[str, dict[str, Any], int]:
    """(KITTI text, result document, number of objects) of one frame: what ``OUT/NNNNNN.{txt,json}`` hold."""
    result = detector.detect(left, right, stereo, align=align, score_threshold=score_threshold)
    return (result_kitti_text(result, detector.info, kitti_score),
            result_document(result, detector.info, result.timing_ms, stereo), int(result.objects.valid.sum()))


def predict_folder(model: str | Path, data: str | Path, out: str | Path, *, subset: str = "training",
                   split: str | Path | None = "val", limit: int | None = None, align: bool = True,
                   score_threshold: float | None = None, kitti_score: str = DEFAULT_KITTI_SCORE,
                   backend: str | None = None, threads: int | None = None, test_time_flip: bool = False,
                   progress: bool = True, skip: Collection[str] = ()) -> dict:
    """Run ``model`` over the first ``limit`` frames of ``split`` of ``data``'s ``subset`` into ``out``,
    but for the frames in ``skip`` (done by an interrupted run); returns ``{"frames", "objects"}`` of
    the frames run here. ``backend`` None: the default backend; ``threads`` None: 2."""
    folder = KittiFolder(data, subset)
    frame_ids = [f for f in select_frames(folder, split, limit) if f not in skip]
    detector = Detector(model, intra_op_threads=threads or DEFAULT_THREADS, backend=backend or DEFAULT_BACKEND,
                        test_time_flip=test_time_flip)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    n_objects = 0
    for frame_id in tqdm(frame_ids, desc="predict", unit="frame", disable=not progress):
        kitti_text, document, n = frame_outputs(
            detector, folder.read_left(frame_id), folder.read_right(frame_id), folder.calib(frame_id).stereo,
            align=align, score_threshold=score_threshold, kitti_score=kitti_score)
        write_prediction(out, frame_id, kitti_text, document)
        n_objects += n
    return {"frames": len(frame_ids), "objects": n_objects}
