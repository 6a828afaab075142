"""The one 3D box convention of the project: KITTI's.

A box is ``(x, y, z, h, w, l, ry)`` in the ``rect`` frame (x right, y down, z forward, metres):
``(x, y, z)`` is the **bottom centre** (the box spans ``y - h`` to ``y``), ``l`` lies along the
object's heading, ``ry`` is the rotation about the y axis (radians, 0 = heading along +x).
``alpha = ry - arctan2(x, z)`` is the observation angle (viewpoint), wrapped to [-pi, pi).

Corner order (``corners_from_boxes``): 0-3 are the bottom corners, 4-7 the top corners above
them; in the object's frame corner k of the bottom is at ``(l/2 * sx_k, 0, w/2 * sz_k)`` with
``sx = (+1, +1, -1, -1)`` and ``sz = (+1, -1, -1, +1)``. The keypoint head's corner index is an
index into 0-3.
"""

from __future__ import annotations

import numpy as np

from geometry.errors import ShapeError
from geometry.shapes import check_shape

# The 8 corners in the object frame (before yaw) as multiples of (l/2, h, w/2): bottom 0-3, top 4-7.
CORNER_SIGNS = np.array([[1.0, 0.0, 1.0], [1.0, 0.0, -1.0], [-1.0, 0.0, -1.0], [-1.0, 0.0, 1.0],
                         [1.0, -1.0, 1.0], [1.0, -1.0, -1.0], [-1.0, -1.0, -1.0], [-1.0, -1.0, 1.0]])
_SX, _SY, _SZ = CORNER_SIGNS.T


def wrap_angle(rad: np.ndarray) -> np.ndarray:
    """Wrap angles to [-pi, pi)."""
    return (np.asarray(rad, dtype=np.float64) + np.pi) % (2.0 * np.pi) - np.pi


def alpha_from_ry(ry_rad: np.ndarray, x: np.ndarray, z: np.ndarray) -> np.ndarray:
    """Observation angle from the yaw and the position (any broadcastable shapes)."""
    return wrap_angle(np.asarray(ry_rad) - np.arctan2(x, z))


def ry_from_alpha(alpha_rad: np.ndarray, x: np.ndarray, z: np.ndarray) -> np.ndarray:
    """Yaw from the observation angle and the position (inverse of :func:`alpha_from_ry`)."""
    return wrap_angle(np.asarray(alpha_rad) + np.arctan2(x, z))


def matrix_from_ry(ry_rad: np.ndarray) -> np.ndarray:
    """(*,) yaw -> (*, 3, 3) rotation about the y axis, object frame to ``rect``."""
    ry = np.asarray(ry_rad, dtype=np.float64)
    c, s = np.cos(ry), np.sin(ry)
    zero, one = np.zeros_like(ry), np.ones_like(ry)
    return np.stack([np.stack([c, zero, s], -1),
                     np.stack([zero, one, zero], -1),
                     np.stack([-s, zero, c], -1)], -2)


def corners_from_boxes(xyz_bottom: np.ndarray, hwl: np.ndarray, ry_rad: np.ndarray) -> np.ndarray:
    """(N, 3) bottom centres, (N, 3) dimensions h w l, (N,) yaw -> (N, 8, 3) corners in ``rect``."""
    xyz_bottom = np.asarray(xyz_bottom, dtype=np.float64)
    hwl = np.asarray(hwl, dtype=np.float64)
    check_shape(xyz_bottom, ("N", 3), "xyz_bottom")
    check_shape(hwl, ("N", 3), "hwl")
    ry = np.asarray(ry_rad, dtype=np.float64).reshape(-1)
    if ry.shape[0] != xyz_bottom.shape[0] or hwl.shape[0] != xyz_bottom.shape[0]:
        raise ShapeError(f"corners_from_boxes: {xyz_bottom.shape[0]} locations, {hwl.shape[0]} dimensions "
                         f"and {ry.shape[0]} yaws")
    h, w, l = hwl[:, 0:1], hwl[:, 1:2], hwl[:, 2:3]
    local = np.stack([l / 2 * _SX, h * _SY, w / 2 * _SZ], axis=-1)  # (N, 8, 3)
    rot = matrix_from_ry(ry)  # (N, 3, 3)
    return np.einsum("nij,nkj->nki", rot, local) + xyz_bottom[:, None, :]


def center_from_bottom(xyz_bottom: np.ndarray, h: np.ndarray) -> np.ndarray:
    """(N, 3) bottom centres and (N,) heights -> (N, 3) geometric centres."""
    out = np.array(xyz_bottom, dtype=np.float64, copy=True)
    out[..., 1] -= np.asarray(h) / 2.0
    return out


def bottom_from_center(xyz_center: np.ndarray, h: np.ndarray) -> np.ndarray:
    """(N, 3) geometric centres and (N,) heights -> (N, 3) bottom centres (KITTI locations)."""
    out = np.array(xyz_center, dtype=np.float64, copy=True)
    out[..., 1] += np.asarray(h) / 2.0
    return out
