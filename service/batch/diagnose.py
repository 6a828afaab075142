"""Which network output limits the 3D boxes: what ``stereo-rcnn diagnose`` runs.

Runs the exported model on each frame of a labelled KITTI-layout folder exactly as the service does
(:class:`service.inference.detector.Detector`), then :mod:`geometry.eval.diagnose` replaces one group
of outputs at a time by its ground-truth value and scores each variant.
"""

from __future__ import annotations

from pathlib import Path

from tqdm import tqdm

from geometry.eval.diagnose import DiagnoseAccumulator
from geometry.kitti.dataset import KittiFolder, select_frames
from service.inference.detector import Detector


def diagnose_model(model: str | Path, data: str | Path, *, split: str | Path | None = "val",
                   limit: int | None = None, score_threshold: float | None = None, align: bool = True,
                   threads: int = 2, progress: bool = True) -> dict:
    """The summary of :class:`geometry.eval.diagnose.DiagnoseAccumulator` over the first ``limit``
    frames of ``split`` of ``data``, with ``"model"`` added."""
    folder = KittiFolder(data)
    if not folder.has_labels():
        raise ValueError(f"{data}: no training/label_2 folder: diagnose needs labels")
    frame_ids = select_frames(folder, split, limit)
    detector = Detector(model, intra_op_threads=threads)
    acc = DiagnoseAccumulator(tuple(detector.class_names), align=align, silhouette=detector.silhouette)
    for frame_id in tqdm(frame_ids, desc="diagnose", unit="frame", disable=not progress):
        left, right = folder.read_left(frame_id), folder.read_right(frame_id)
        stereo = folder.calib(frame_id).stereo
        # the network's detections in the images' pixels; the 3D part is redone per variant
        dets = detector.detect(left, right, stereo, align=False, score_threshold=score_threshold).detections
        acc.add_frame(dets, folder.labels(frame_id), stereo, left, right)
    summary = acc.summary()
    summary["model"] = str(model)
    return summary
