"""Per-object output records: the /detect object dicts (docs/SERVICE.md) and KITTI result lines (16 fields).

Both take the detections and the :class:`geometry.pipeline.objects3d.Objects3D` of one image, row for row,
and leave out the objects that are not reported (``Objects3D.valid``: status "ok" and a finite
pose; not converged, rejected input and boxes outside the plausibility bounds are left out);
:func:`dropped_records` lists those with the reason. Non-finite keypoint values become ``null``.
Pixel fields are those of the detections (the submitted images' pixels after ``rescaled``).
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

from geometry.detections import Detections
from geometry.errors import ShapeError
from geometry.kitti.labels import KittiObject
from geometry.pipeline.objects3d import EDGE_NAMES, Objects3D


def _class_name(label: int, class_names: Sequence[str]) -> str:
    if not 1 <= label <= len(class_names):
        raise ShapeError(f"label {label} is outside the model's {len(class_names)} classes")
    return str(class_names[label - 1])


def _check_rows(dets: Detections, objs: Objects3D) -> None:
    if len(dets) != len(objs):
        raise ShapeError(f"{len(dets)} detections but {len(objs)} 3D objects")


def _floats(values: np.ndarray, digits: int) -> list[float | None]:
    return [_num(v, digits) for v in np.asarray(values).ravel()]


def _num(value: float, digits: int) -> float | None:
    """A JSON-safe rounded number; None for NaN/inf (e.g. a keypoint the network did not give)."""
    value = float(value)
    return round(value, digits) if np.isfinite(value) else None


def object_records(dets: Detections, objs: Objects3D, class_names: Sequence[str]) -> list[dict]:
    """The ``objects`` list of the /detect response (docs/SERVICE.md, "The result document"), JSON-ready.

    Pixels are rounded to 0.01 px, metres to 1 mm, angles to 1e-4 rad, scores to 1e-4.
    """
    _check_rows(dets, objs)
    out = []
    for i in np.flatnonzero(objs.valid):  # building one dict per object: a loop over records
        h, w, l = objs.dimensions[i]
        out.append({
            "class": _class_name(int(dets.labels[i]), class_names),
            "score": round(float(dets.scores[i]), 4),
            "score_3d": None if objs.score_3d is None else _num(objs.score_3d[i], 4),
            "depth_interval_m": (None if objs.depth_interval is None or not np.all(np.isfinite(objs.depth_interval[i]))
                                 else _floats(objs.depth_interval[i], 3)),
            "box_left": _floats(dets.boxes_left[i], 2),
            "box_right": _floats(dets.boxes_right[i], 2),
            "keypoints": {"perspective_u": _num(dets.keypoint_u[i], 2),
                          "perspective_corner": int(dets.keypoint_corner[i]),
                          "boundary_u": _floats(dets.boundary_u[i], 2)},
            "dimensions": {"height": round(float(h), 3), "width": round(float(w), 3), "length": round(float(l), 3)},
            "location": _floats(objs.location[i], 3),
            "rotation_y": round(float(objs.rotation_y[i]), 4),
            "alpha": round(float(objs.alpha[i]), 4),
            "depth_coarse": round(float(objs.depth_coarse[i]), 3),
            "aligned": bool(objs.aligned[i]),
            "corners": [_floats(c, 3) for c in objs.corners[i]],
            "estimate": _estimate_notes(objs, i),
        })
    return out


def _estimate_notes(objs: Objects3D, i: int) -> dict:
    """How the box of row i was solved: truncated edges, keypoint use, retries, notes."""
    edges = [] if objs.edges_used is None else [n for n, u in zip(EDGE_NAMES, objs.edges_used[i]) if not u]
    return {"truncated_edges": edges,
            "keypoint_used": None if objs.keypoint_used is None else bool(objs.keypoint_used[i]),
            "retried": None if objs.retried is None else bool(objs.retried[i]),
            "dimensions_fitted": None if objs.dimensions_fitted is None else bool(objs.dimensions_fitted[i]),
            "note": (str(objs.reason[i]) or None) if objs.reason is not None else None}


def dropped_records(dets: Detections, objs: Objects3D, class_names: Sequence[str]) -> list[dict]:
    """The detections left out of :func:`object_records`, with why: ``class``, ``score``,
    ``box_left``, ``box_right``, ``status`` ("not_converged", "invalid_input", "implausible") and
    ``reason``."""
    _check_rows(dets, objs)
    out = []
    for i in np.flatnonzero(~objs.valid):
        status = str(objs.status[i])
        reason = "" if objs.reason is None else str(objs.reason[i])
        out.append({"class": _class_name(int(dets.labels[i]), class_names), "score": round(float(dets.scores[i]), 4),
                    "box_left": _floats(dets.boxes_left[i], 2), "box_right": _floats(dets.boxes_right[i], 2),
                    "status": status, "reason": reason or ("non-finite pose" if status == "ok" else status)})
    return out


KITTI_SCORES = ("detection", "3d")
# the default: a KITTI line ranks every metric, the 3D ones included, by its one score, and the
# 3D confidence ranks 3D boxes better (docs/GEOMETRY.md 1e); rows without one keep the detection score
DEFAULT_KITTI_SCORE = "3d"


def kitti_objects(dets: Detections, objs: Objects3D, class_names: Sequence[str], *,
                  kitti_score: str = DEFAULT_KITTI_SCORE) -> list[KittiObject]:
    """KITTI result objects (truncation and occlusion unknown: -1), scored by the 3D confidence
    (``kitti_score="3d"``, the default: ``objs.score_3d``, the detection score where there is none)
    or by the detection score (``"detection"``). KITTI ranks every metric, the 3D ones included,
    by this one number."""
    _check_rows(dets, objs)
    if kitti_score not in KITTI_SCORES:
        raise ValueError(f"kitti_score must be one of {', '.join(KITTI_SCORES)}, got {kitti_score!r}")
    use_3d = kitti_score == "3d" and objs.score_3d is not None
    out = []
    for i in np.flatnonzero(objs.valid):
        out.append(KittiObject(
            type=_class_name(int(dets.labels[i]), class_names), truncated=-1.0, occluded=-1,
            alpha=float(objs.alpha[i]), bbox=tuple(float(v) for v in dets.boxes_left[i]),
            dimensions=tuple(float(v) for v in objs.dimensions[i]),
            location=tuple(float(v) for v in objs.location[i]), rotation_y=float(objs.rotation_y[i]),
            score=float(objs.score_3d[i]) if use_3d and np.isfinite(objs.score_3d[i]) else float(dets.scores[i])))
    return out


def kitti_lines(dets: Detections, objs: Objects3D, class_names: Sequence[str], *,
                kitti_score: str = DEFAULT_KITTI_SCORE) -> list[str]:
    """KITTI result-file lines (16 fields: type trunc occ alpha bbox4 h w l x y z ry score)."""
    return [obj.to_line() for obj in kitti_objects(dets, objs, class_names, kitti_score=kitti_score)]
