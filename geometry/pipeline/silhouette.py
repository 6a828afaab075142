"""Label boxes versus projected 3D boxes: the box silhouette of a class.

A KITTI 2D label box is tight around the object's *visible pixels*; the 3D box estimator models
each box edge as the projection of a 3D box corner. For a car the two differ: its rounded corners,
sloped ends and wheels lie inside the 3D box, so the label box is narrower and lower-topped than the
projected box (measured on this project's synthetic cars: each side about 7.5 % of the projected
width, the bottom 4 % and the top 1 % of its height). A network trained on label boxes predicts the
narrower box, and an estimator that takes it for the projected box places the car too far away
(about 15 % of the depth) and, once the depth is fixed by the dense alignment, turns it to make its
projection narrower.

The fix here is a calibrated measurement model: per class, the median fractions (left, top, right,
bottom) by which the label box lies inside the projected box, fitted on the training labels
(:func:`fit_box_silhouette`) and stored with the model; :func:`to_projected_boxes` maps the
network's boxes back to projected boxes before the geometry runs. Zero fractions (the default)
leave boxes unchanged.

:func:`label_right_box` is the definition of a label's right-image box (the training target): the
left label box shifted, edge by edge, by the disparity of the 3D box's extreme corners.
"""

from __future__ import annotations

from typing import Iterable

import numpy as np

from geometry.boxes3d import corners_from_boxes
from geometry.calib import RectifiedStereo
from geometry.errors import ShapeError
from geometry.kitti.labels import KittiObject, labels_to_arrays

SIDES = ("left", "top", "right", "bottom")
MAX_SIDE_FRACTION = 0.3
# the labels a fit uses: fully visible, large enough for pixel-accurate edges
FIT_MAX_TRUNCATION = 0.05
FIT_MAX_OCCLUSION = 0
FIT_MIN_HEIGHT_PX = 25.0
FIT_MIN_DEPTH_M = 2.0


def check_silhouette(silhouette: np.ndarray, num_classes: int | None = None) -> np.ndarray:
    """(C, 4) float64 fractions (left, top, right, bottom), each in [0, MAX_SIDE_FRACTION]."""
    s = np.asarray(silhouette, dtype=np.float64)
    if s.ndim != 2 or s.shape[1] != 4 or (num_classes is not None and s.shape[0] != num_classes):
        want = f"({num_classes if num_classes is not None else 'C'}, 4)"
        raise ShapeError(f"box silhouette: expected shape {want} (left, top, right, bottom per class), got {s.shape}")
    if not np.all(np.isfinite(s)) or np.any(s < 0) or np.any(s > MAX_SIDE_FRACTION):
        raise ShapeError(f"box silhouette fractions must be finite and in [0, {MAX_SIDE_FRACTION}], got {s.tolist()}")
    return s


def _per_row(silhouette: np.ndarray, labels: np.ndarray) -> np.ndarray:
    s = check_silhouette(silhouette)
    idx = np.asarray(labels, dtype=np.int64) - 1
    if idx.size and (idx.min() < 0 or idx.max() >= s.shape[0]):
        raise ShapeError(f"labels must be 1..{s.shape[0]} for a silhouette of {s.shape[0]} classes")
    return s[idx]


def to_projected_boxes(boxes: np.ndarray, labels: np.ndarray, silhouette: np.ndarray) -> np.ndarray:
    """(N, 4) label-style boxes x1 y1 x2 y2 -> the projected 3D boxes they stand for.

    labels: (N,) 1-based class of each row; silhouette: (C, 4). The projected box's width is the
    label width / (1 - left - right) (height likewise); each edge moves out by its fraction of it.
    Works for left and right boxes alike (a right box is the left box shifted by disparities)."""
    b = np.asarray(boxes, dtype=np.float64).reshape(-1, 4)
    s = _per_row(silhouette, labels)
    w = (b[:, 2] - b[:, 0]) / (1.0 - s[:, 0] - s[:, 2])
    h = (b[:, 3] - b[:, 1]) / (1.0 - s[:, 1] - s[:, 3])
    return np.stack([b[:, 0] - s[:, 0] * w, b[:, 1] - s[:, 1] * h, b[:, 2] + s[:, 2] * w, b[:, 3] + s[:, 3] * h], axis=1)


def to_label_boxes(boxes: np.ndarray, labels: np.ndarray, silhouette: np.ndarray) -> np.ndarray:
    """The inverse of :func:`to_projected_boxes`."""
    b = np.asarray(boxes, dtype=np.float64).reshape(-1, 4)
    s = _per_row(silhouette, labels)
    w, h = b[:, 2] - b[:, 0], b[:, 3] - b[:, 1]
    return np.stack([b[:, 0] + s[:, 0] * w, b[:, 1] + s[:, 1] * h, b[:, 2] - s[:, 2] * w, b[:, 3] - s[:, 3] * h], axis=1)


def label_right_box(bbox_left: np.ndarray, u_left: np.ndarray, u_right: np.ndarray, width: int) -> np.ndarray:
    """(N, 4) right-image boxes of labels: the left label box (N, 4), each vertical edge moved by the
    disparity of the extreme 3D box corner on its side (u_left, u_right: (N, 8) corner u in the
    left and right image), clipped to [0, width - 1]; y1, y2 stay (rectified pair)."""
    bl = np.asarray(bbox_left, dtype=np.float64).reshape(-1, 4)
    x1 = bl[:, 0] + (u_right.min(axis=1) - u_left.min(axis=1))
    x2 = bl[:, 2] + (u_right.max(axis=1) - u_left.max(axis=1))
    return np.stack([np.clip(x1, 0, width - 1), bl[:, 1], np.clip(x2, 0, width - 1), bl[:, 3]], axis=1)


def silhouette_samples(labels: list[KittiObject], stereo: RectifiedStereo,
                       classes: tuple[str, ...]) -> tuple[np.ndarray, np.ndarray]:
    """Per fully visible labelled object of one frame: (M,) 0-based class index and (M, 4) the
    fractions by which its label box lies inside its projected 3D box (may be negative)."""
    objs = [o for o in labels if o.type in classes]
    if not objs:
        return np.zeros(0, np.int64), np.zeros((0, 4))
    a = labels_to_arrays(objs)
    height = a["bbox"][:, 3] - a["bbox"][:, 1]
    keep = ((a["truncated"] <= FIT_MAX_TRUNCATION) & (a["occluded"] <= FIT_MAX_OCCLUSION)
            & (height >= FIT_MIN_HEIGHT_PX) & (a["location"][:, 2] >= FIT_MIN_DEPTH_M))
    if not keep.any():
        return np.zeros(0, np.int64), np.zeros((0, 4))
    corners = corners_from_boxes(a["location"][keep], a["dimensions"][keep], a["rotation_y"][keep])
    ok = np.all(corners[..., 2] > 0.1, axis=1)  # every corner in front of the camera
    uv, bbox = stereo.project_left(corners[ok]), a["bbox"][keep][ok]
    proj = np.stack([uv[..., 0].min(1), uv[..., 1].min(1), uv[..., 0].max(1), uv[..., 1].max(1)], axis=1)
    w = np.maximum(proj[:, 2] - proj[:, 0], 1e-6)
    h = np.maximum(proj[:, 3] - proj[:, 1], 1e-6)
    frac = np.stack([(bbox[:, 0] - proj[:, 0]) / w, (bbox[:, 1] - proj[:, 1]) / h,
                     (proj[:, 2] - bbox[:, 2]) / w, (proj[:, 3] - bbox[:, 3]) / h], axis=1)
    cls = np.array([classes.index(t) for t in a["type"][keep][ok]], dtype=np.int64)
    return cls, frac


def fit_box_silhouette(frames: Iterable[tuple[list[KittiObject], RectifiedStereo]], classes: tuple[str, ...],
                       min_samples: int = 20) -> tuple[np.ndarray, np.ndarray]:
    """Median label-inside-projection fractions per class over training frames.

    frames: (labels, stereo) per frame. Returns ((C, 4) silhouette, (C,) samples used). A class
    with fewer than ``min_samples`` fully visible labels gets zeros (boxes left as they are);
    medians are clipped to [0, MAX_SIDE_FRACTION] (a label box larger than the projection is
    annotation noise, not a shape)."""
    samples: list[list[np.ndarray]] = [[] for _ in classes]
    for labels, stereo in frames:
        cls, frac = silhouette_samples(labels, stereo, classes)
        for c in np.unique(cls):
            samples[int(c)].append(frac[cls == c])
    out = np.zeros((len(classes), 4))
    counts = np.zeros(len(classes), dtype=np.int64)
    for c, parts in enumerate(samples):
        if parts:
            frac = np.concatenate(parts)
            counts[c] = frac.shape[0]
            if counts[c] >= min_samples:
                out[c] = np.clip(np.median(frac, axis=0), 0.0, MAX_SIDE_FRACTION)
    return out, counts


def fit_box_silhouette_folder(root, split: str | None, classes: tuple[str, ...], progress: bool = True,
                              min_samples: int = 20) -> tuple[np.ndarray, np.ndarray]:
    """:func:`fit_box_silhouette` over the labelled frames of a KITTI-layout folder's ``split``
    (None: every frame)."""
    from tqdm import tqdm

    from geometry.kitti.dataset import KittiFolder

    folder = KittiFolder(root)
    ids = folder.split_ids(split)
    frames = ((folder.labels(fid), folder.calib(fid).stereo)
              for fid in tqdm(ids, desc="box silhouette", unit="frame", disable=not progress, mininterval=5))
    return fit_box_silhouette(frames, classes, min_samples)


__all__ = ["SIDES", "check_silhouette", "to_projected_boxes", "to_label_boxes", "label_right_box",
           "silhouette_samples", "fit_box_silhouette", "fit_box_silhouette_folder"]
