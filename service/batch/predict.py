"""``stereo-rcnn predict --model MODEL.onnx``: the /detect pipeline over a KITTI-layout folder.

For each frame of the split: ``OUT/NNNNNN.txt`` (KITTI result lines, 16 fields; an empty file when
nothing is found, so evaluators count the frame) and ``OUT/NNNNNN.json`` (the /detect result document of docs/SERVICE.md
of /detect, plus ``frame_id``). Images are read with the same OpenCV flags and converted by the
same :func:`geometry.kitti.dataset.to_rgb8` as uploads, and the same :class:`service.inference.detector.Detector`
runs them, so ``stereo-rcnn evaluate`` scores an exported model exactly as it is served.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from tqdm import tqdm

from geometry.kitti.dataset import KittiFolder
from geometry.kitti.records import DEFAULT_KITTI_SCORE
from service.inference.backends import DEFAULT_BACKEND
from service.inference.detector import Detector
from service.inference.results import result_document, result_kitti_text


def select_frames(args: argparse.Namespace) -> tuple[KittiFolder, list[str]]:
    """The ``--subset`` folder and the frame ids of ``--split`` (the first ``--limit`` of them)."""
    folder = KittiFolder(args.data, getattr(args, "subset", "training"))
    frame_ids = folder.split_ids(args.split)
    if getattr(args, "limit", None) is not None:
        if args.limit < 1:
            raise ValueError(f"--limit must be >= 1, got {args.limit}")
        frame_ids = frame_ids[: args.limit]
    if not frame_ids:
        raise ValueError(f"split {args.split!r} of {args.data} has no frames")
    return folder, frame_ids


def frame_outputs(detector: Detector, frame_id: str, left, right, stereo, *, align: bool,
                  score_threshold: float | None, kitti_score: str = DEFAULT_KITTI_SCORE) -> tuple[str, str, int]:
    """(KITTI text, JSON text, number of objects) of one frame: what ``OUT/NNNNNN.{txt,json}`` hold."""
    result = detector.detect(left, right, stereo, align=align, score_threshold=score_threshold)
    doc = {"frame_id": frame_id, **result_document(result, detector.info, result.timing_ms, stereo)}
    return (result_kitti_text(result, detector.info, kitti_score), json.dumps(doc, indent=1),
            int(result.objects.valid.sum()))


def write_frame(out: Path, frame_id: str, kitti_text: str, json_text: str) -> None:
    (out / f"{frame_id}.txt").write_text(kitti_text)
    (out / f"{frame_id}.json").write_text(json_text)


def run(args: argparse.Namespace) -> int:
    folder, frame_ids = select_frames(args)
    detector = Detector(args.model, intra_op_threads=getattr(args, "threads", None) or 2,
                        backend=getattr(args, "backend", None) or DEFAULT_BACKEND,
                        test_time_flip=getattr(args, "test_time_flip", False))
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    n_objects = 0
    for frame_id in tqdm(frame_ids, desc="predict", unit="frame"):
        kitti_text, json_text, n = frame_outputs(
            detector, frame_id, folder.read_left(frame_id), folder.read_right(frame_id),
            folder.calib(frame_id).stereo, align=not args.no_align, score_threshold=args.score_threshold,
            kitti_score=getattr(args, "kitti_score", None) or DEFAULT_KITTI_SCORE)
        write_frame(out, frame_id, kitti_text, json_text)
        n_objects += n
    print(f"predict: {len(frame_ids)} frames, {n_objects} objects -> {out}")
    return 0
