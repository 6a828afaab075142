"""One frame's prediction: the result document of /detect and the files ``predict`` writes.

:func:`frame_document` builds the JSON result document of docs/SERVICE.md from a frame's detections
and 3D objects; the HTTP route, ``detect`` and both ``predict`` paths (``--model`` through
:mod:`service.inference.results`, ``--checkpoint`` through :mod:`model.predict`) all build it here, so
a pair gives the same objects whichever way it is run. :func:`write_prediction` is the one writer of
``OUT/NNNNNN.txt`` (KITTI result lines; an empty file when nothing is found, so evaluators count
the frame) and ``OUT/NNNNNN.json`` (the document plus ``frame_id``).
"""

from __future__ import annotations

import hashlib
import json
import math
import os
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from geometry.calib import RectifiedStereo
from geometry.detections import Detections
from geometry.errors import UsageError
from geometry.kitti.records import DEFAULT_KITTI_SCORE, dropped_records, kitti_lines, object_records
from geometry.pipeline.objects3d import Objects3D
from geometry.pipeline.report_thresholds import ReportThresholds
from geometry.projection import add_image_corners


def _finite(value: Any) -> Any:
    """Non-finite floats have no JSON spelling: they become null (a failed estimate, not a number)."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: _finite(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_finite(v) for v in value]
    return value


def frame_document(dets: Detections, objs: Objects3D, class_names: Sequence[str], image_size: tuple[int, int],
                   model: dict[str, Any], timing_ms: dict[str, float] | None = None,
                   stereo: RectifiedStereo | None = None, thresholds: ReportThresholds | None = None,
                   score_3d_skipped: str | None = None) -> dict[str, Any]:
    """The JSON result document (docs/SERVICE.md) of one pair (``timing_ms`` omitted when None).

    ``model``: ``{"name", "version", "preset"}`` of the model that ran. With the pair's ``stereo``,
    each object also gets ``corners_left`` (:mod:`geometry.projection`). With ``thresholds``, the
    boxes below them go to ``uncertain`` and ``thresholds`` records what applied
    (``score_3d_skipped``: why the 3D threshold could not); without, every box is in ``objects``
    (``predict``: AP needs the low scores)."""
    records = _finite(object_records(dets, objs, class_names))
    doc: dict[str, Any] = {
        "objects": records,
        "dropped": _finite(dropped_records(dets, objs, class_names)),
        "image": {"width": int(image_size[0]), "height": int(image_size[1])},
        "model": {"name": model["name"], "version": model["version"], "preset": model["preset"]},
    }
    if thresholds is not None:
        keep, doc["thresholds"] = thresholds.split(dets, objs, score_3d_skipped)
        reported = keep[np.flatnonzero(objs.valid)]
        doc["objects"] = [r for r, k in zip(records, reported) if k]
        doc["uncertain"] = [r for r, k in zip(records, reported) if not k]
    if timing_ms is not None:
        doc["timing_ms"] = {k: round(float(v), 3) for k, v in timing_ms.items()}
    if stereo is not None:
        add_image_corners(doc, stereo)
    return doc


def frame_kitti_text(dets: Detections, objs: Objects3D, class_names: Sequence[str],
                     kitti_score: str = DEFAULT_KITTI_SCORE) -> str:
    """KITTI result lines (16 fields, with the score: :func:`geometry.kitti.records.kitti_objects`),
    one per object; empty when nothing."""
    lines = kitti_lines(dets, objs, class_names, kitti_score=kitti_score)
    return "".join(line.rstrip("\n") + "\n" for line in lines)


def write_prediction(out_dir: str | Path, frame_id: str, kitti_text: str, document: dict[str, Any]) -> None:
    """Write ``NNNNNN.txt`` and ``NNNNNN.json`` of one frame into ``out_dir``, each atomically: an
    evaluator reading the folder meanwhile, or a run stopped halfway, never sees half a file."""
    out_dir = Path(out_dir)
    _write_atomic(out_dir / f"{frame_id}.txt", kitti_text)
    _write_atomic(out_dir / f"{frame_id}.json", json.dumps({"frame_id": frame_id, **document}, indent=1))


def _write_atomic(path: Path, text: str) -> None:
    # a temporary name in the same folder (the same file system), then a rename over the target
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


MANIFEST_NAME = "predict.json"


def prediction_manifest(model: str | Path, options: dict[str, Any]) -> dict[str, Any]:
    """What a predict run's output depends on: the model file (its name and SHA-256) and the options."""
    path = Path(model)
    digest = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            digest.update(block)
    return {"model": {"file": path.name, "sha256": digest.hexdigest()},
            "options": {k: (str(v) if isinstance(v, Path) else v) for k, v in sorted(options.items())}}


def start_prediction_folder(out_dir: str | Path, manifest: dict[str, Any], resume: bool) -> frozenset[str]:
    """Open a predict run's output folder; returns the frames whose results are complete.

    A new run writes ``predict.json`` (the manifest) and redoes every frame. ``resume`` keeps the
    frames an interrupted run finished (``NNNNNN.json`` is written after ``NNNNNN.txt``, each
    atomically, so a frame with its ``.json`` is whole), and refuses (:class:`UsageError`) a folder
    written with another model or other options, or with no manifest."""
    out_dir = Path(out_dir)
    path = out_dir / MANIFEST_NAME
    if not resume:
        out_dir.mkdir(parents=True, exist_ok=True)
        _write_atomic(path, json.dumps(manifest, indent=1))
        return frozenset()
    try:
        before = json.loads(path.read_text())
    except (OSError, ValueError):
        raise UsageError(f"--resume: {path} is missing or unreadable: nothing to resume (run without --resume)") from None
    if before != manifest:
        old, new = before.get("options") or {}, manifest["options"]
        changes = [f"--{k.replace('_', '-')} {old.get(k)!r} -> {new.get(k)!r}"
                   for k in sorted(set(old) | set(new)) if old.get(k) != new.get(k)]
        if before.get("model") != manifest["model"]:
            changes.append("another model (file or weights)")
        raise UsageError(f"--resume: {out_dir} was written with other settings ({'; '.join(changes)}); resume with "
                         "the same model and flags, or start again without --resume")
    return frozenset(p.stem for p in out_dir.glob("*.json") if p.name != MANIFEST_NAME)
