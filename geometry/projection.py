"""Image-space corners of the result objects: what a client needs to draw the boxes without a camera model.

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


def add_image_corners(document: dict[str, Any], stereo: RectifiedStereo) -> dict[str, Any]:
    """Add ``corners_left`` to each object of ``document`` in place; returns ``document``."""
    objects = document.get("objects", [])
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
