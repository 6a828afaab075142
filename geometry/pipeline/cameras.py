"""The rectified cameras as the 3D pipeline sees them: normalised image coordinates and offsets.

Both cameras are modelled with their full projection matrices: P2 = K [I | t2] is not a pure
intrinsic matrix in KITTI, so the normalised projection of a point X is ``(X + o) / (Z + o_z)``
with each camera's own offset ``o`` (:func:`geometry.calib.camera_offset`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from geometry.calib import RectifiedStereo, camera_offset


@dataclass(frozen=True)
class NormalisedCamera:
    """One rectified camera as the pipeline sees it: normalisation and its offset in ``rect``."""

    fx: float
    fy: float
    cx: float
    cy: float
    offset: np.ndarray  # (3,): normalised projection is (X + ox, Y + oy) / (Z + oz)


def camera_offsets(stereo: RectifiedStereo) -> tuple[NormalisedCamera, NormalisedCamera]:
    """The left and right cameras of ``stereo`` with their ``rect``-frame offsets
    (:func:`geometry.calib.camera_offset`)."""
    cams = [NormalisedCamera(float(P[0, 0]), float(P[1, 1]), float(P[0, 2]), float(P[1, 2]), camera_offset(P))
            for P in (stereo.P2, stereo.P3)]
    return cams[0], cams[1]
