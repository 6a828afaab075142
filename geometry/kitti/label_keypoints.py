"""The keypoints a KITTI label implies: what the network is trained to output, and so what the oracle gives.

One view (a camera ``P`` of the pair) at a time; both :func:`model.targets.frame_targets` (the
training targets, both views) and :func:`geometry.eval.oracle.truth_measurements` (the left view's
measurements of a perfect network) call :func:`view_keypoints`, so the oracle measures the geometry
on exactly the keypoints a network learns.

- Perspective keypoint: the bottom corner (0-3, :mod:`geometry.boxes3d` order) nearest to the
  camera's centre (3D distance), if its projection lies strictly inside the 2D box, more than
  ``EDGE_MARGIN_PX`` from both edges; otherwise -1 (only one face visible) and u 0.
- Boundary keypoints: the first and last visible pixel column (centres at integer u) of the 2D box
  after removing the columns covered by nearer occluders (:func:`occluder_mask`: types
  ``OCCLUDER_TYPES``, nearer by the location's distance from the camera) whose 2D box overlaps it
  vertically by at least half its height; the box's own edges when nothing is visible.
"""

from __future__ import annotations

import numpy as np

from geometry.calib import RectifiedStereo, camera_offset
from geometry.projection import MIN_DEPTH_M  # a corner nearer to a camera plane has no usable projection

OCCLUDER_TYPES = ("Car", "Van", "Truck", "Misc")
EDGE_MARGIN_PX = 1.0


def in_front(P: np.ndarray, corners: np.ndarray) -> np.ndarray:
    """(N,) bool: all 8 corners (N, 8, 3) in ``rect`` more than ``MIN_DEPTH_M`` in front of the camera of ``P``."""
    return np.all(corners[..., 2] + P[2, 3] > MIN_DEPTH_M, axis=1)


def occluder_mask(types: np.ndarray, corners: np.ndarray, stereo: RectifiedStereo) -> np.ndarray:
    """(N,) bool: the labels that can hide another (their type, and in front of both cameras)."""
    return np.isin(types, OCCLUDER_TYPES) & in_front(stereo.P2, corners) & in_front(stereo.P3, corners)


def view_keypoints(P: np.ndarray, corners: np.ndarray, locations: np.ndarray, boxes: np.ndarray,
                   occluder_boxes: np.ndarray, occluder_locations: np.ndarray, width: int
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The keypoints of N labelled objects in the view of camera ``P`` (3, 4).

    corners: (N, 8, 3) their 3D box corners in ``rect`` (in front of the camera); locations: (N, 3);
    boxes: (N, 4) their 2D boxes in this view; occluder_boxes (M, 4) / occluder_locations (M, 3):
    those of the labels that may hide them (:func:`occluder_mask`; the objects themselves may be
    among them); width: the image's width in pixels.

    Returns corner (N,) int64 (-1: none), u (N,) float64 (0 where the corner is -1) and the
    boundary keypoints (N, 2) float64.
    """
    offset = camera_offset(P)
    uvw = corners @ P[:, :3].T + P[:, 3]
    uv_bottom = uvw[:, :4, :2] / uvw[:, :4, 2:3]
    corner_distance = np.linalg.norm(corners[:, :4] + offset, axis=2)
    corner, u = _perspective_keypoints(uv_bottom, corner_distance, boxes)
    boundary = _boundary_keypoints(boxes, np.linalg.norm(locations + offset, axis=1), occluder_boxes,
                                   np.linalg.norm(occluder_locations + offset, axis=1), width)
    return corner, u, boundary


def _perspective_keypoints(uv_bottom: np.ndarray, distance: np.ndarray, boxes: np.ndarray
                           ) -> tuple[np.ndarray, np.ndarray]:
    """uv_bottom (N, 4, 2), distance (N, 4) of the bottom corners, boxes (N, 4) -> corner (N,) int64, u (N,)."""
    nearest = np.argmin(distance, axis=1)
    u = np.take_along_axis(uv_bottom[..., 0], nearest[:, None], axis=1)[:, 0]
    inside = (u > boxes[:, 0] + EDGE_MARGIN_PX) & (u < boxes[:, 2] - EDGE_MARGIN_PX)
    return np.where(inside, nearest, -1).astype(np.int64), np.where(inside, u, 0.0)


def _boundary_keypoints(boxes: np.ndarray, distance: np.ndarray, occ_boxes: np.ndarray, occ_distance: np.ndarray,
                        width: int) -> np.ndarray:
    """Visible u extent of each box (N, 4) after occlusion by nearer occluders (M, 4) -> (N, 2).

    Pixel centres are at integer u (KITTI); a column is covered when its centre lies in an
    occluder's u range. Vectorised as an (N, M, W) mask (N, M are tens, W about a thousand)."""
    n = boxes.shape[0]
    if n == 0:
        return np.zeros((0, 2))
    cols = np.arange(width, dtype=np.float64)                           # (W,)
    in_box = (cols[None] >= boxes[:, 0:1]) & (cols[None] <= boxes[:, 2:3])  # (N, W)
    h = np.maximum(boxes[:, 3] - boxes[:, 1], 1e-6)
    v_overlap = (np.minimum(boxes[:, None, 3], occ_boxes[None, :, 3])
                 - np.maximum(boxes[:, None, 1], occ_boxes[None, :, 1]))   # (N, M)
    occludes = (occ_distance[None, :] < distance[:, None] - 1e-6) & (v_overlap >= 0.5 * h[:, None])
    in_occ = (cols[None] >= occ_boxes[:, 0:1]) & (cols[None] <= occ_boxes[:, 2:3])  # (M, W)
    covered = (occludes[:, :, None] & in_occ[None]).any(axis=1)         # (N, W)
    visible = in_box & ~covered
    any_vis = visible.any(axis=1)
    first = np.argmax(visible, axis=1).astype(np.float64)
    last = (width - 1 - np.argmax(visible[:, ::-1], axis=1)).astype(np.float64)
    left = np.where(any_vis, np.maximum(first, boxes[:, 0]), boxes[:, 0])
    right = np.where(any_vis, np.minimum(last, boxes[:, 2]), boxes[:, 2])
    return np.stack([left, right], axis=1)
