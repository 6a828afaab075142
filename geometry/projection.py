"""3D boxes to image space: their 2D boxes in each view, and the image corners of a result document.

:func:`project_boxes` gives the left and right 2D boxes of 3D box corners (the extent of their
projections, clipped to the image): the box the 3D estimator models, the training target of a
projected-box head (:mod:`model.targets`), the oracle's measurements and the 3D confidence's
reprojection feature.

``add_image_corners`` puts ``corners_left`` (8 x [u, v], left-image pixels, the corner order of
``corners``) on every object of a /detect document. It is ``null`` for an object with a corner
closer than 0.1 m to the camera plane (or behind it), whose projection would wrap around; the page
and any other client then skip that box, as :mod:`service.inference.visualize` does.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from geometry.calib import RectifiedStereo

MIN_DEPTH_M = 0.1
_ROUND_PX = 2


def project_boxes(stereo: RectifiedStereo, corners: np.ndarray, image_size: tuple[int, int]
                  ) -> tuple[np.ndarray, np.ndarray]:
    """(N, 8, 3) corners -> left and right (N, 4) boxes, extents of the projections clipped to the image."""
    w, h = image_size
    hi = np.array([w - 1, h - 1, w - 1, h - 1], dtype=np.float64)
    out = []
    for uv in (stereo.project_left(corners), stereo.project_right(corners)):
        out.append(np.clip(np.concatenate([uv.min(1), uv.max(1)], axis=1), 0.0, hi))
    return out[0], out[1]


def add_image_corners(document: dict[str, Any], stereo: RectifiedStereo) -> dict[str, Any]:
    """Add ``corners_left`` to each object of ``document`` (``objects`` and ``uncertain``) in place;
    returns ``document``. ``stereo``: anything with ``project_left`` of the corners' frame."""
    objects = document.get("objects", []) + document.get("uncertain", [])
    if not objects:
        return document
    corners_in_rect = np.array([o["corners"] for o in objects], dtype=np.float64)  # (N, 8, 3)
    uv_left = stereo.project_left(corners_in_rect)  # (N, 8, 2)
    drawable = np.all(np.isfinite(corners_in_rect), axis=(1, 2)) & np.all(corners_in_rect[:, :, 2] >= MIN_DEPTH_M,
                                                                            axis=1)  # (N,)
    uv_left = np.round(uv_left, _ROUND_PX)
    for obj, uv, ok in zip(objects, uv_left, drawable):
        obj["corners_left"] = uv.tolist() if ok else None
    return document
