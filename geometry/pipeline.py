"""The 3D part of the pipeline after the network: estimator -> dense alignment -> rectify.

Shared by ``model.predict`` and the service (docs/CONTRACTS.md). Input detections must already be
in the pixels of the images passed here (``Detections.rescaled``).

Stages, per object (all batched over the N detections):

1. :func:`geometry.estimator.estimate_boxes` from the stereo boxes, keypoint, dimensions and
   viewpoint: the coarse box (``depth_coarse``).
2. :func:`geometry.alignment.align_boxes`: the depth that best explains the images.
3. Rectify: x and y are first scaled along the left camera's ray to the aligned depth (the box keeps
   its projection), then the estimator re-solves x, y, theta with z fixed. Where that solve fails,
   the scaled box is kept.

An object the estimator rejects (``status == "invalid_input"``) has NaN pose fields; records and
KITTI lines leave it out. An object with too few valid pixels keeps its coarse box
(``aligned`` False, ``align_status == "too_few_pixels"``).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from geometry.alignment import AlignmentOptions, align_boxes
from geometry.boxes3d import alpha_from_ry, corners_from_boxes
from geometry.calib import RectifiedStereo
from geometry.detections import Detections
from geometry.errors import ShapeError
from geometry.estimator import STATUS_INVALID, STATUS_OK, EstimatorOptions, camera_offsets, estimate_boxes

ALIGN_DISABLED = "disabled"
ALIGN_SKIPPED = "skipped"  # the estimator gave no box to align


@dataclass(frozen=True)
class Objects3D:
    """3D boxes of N detections (row i belongs to detection i), float64.

    location: (N, 3) bottom centre in ``rect`` metres (KITTI location); dimensions: (N, 3) h w l;
    rotation_y, alpha: (N,) radians (alpha from the final pose); corners: (N, 8, 3) ``rect``,
    :mod:`geometry.boxes3d` order; depth_coarse: (N,) the estimator's z before alignment;
    aligned: (N,) bool; status: (N,) str, the estimator's status of the final box ("ok",
    "not_converged", "invalid_input"); align_status: (N,) str ("aligned", "too_few_pixels",
    "disabled", "skipped"); timing_ms: {"estimate": ms, "align": ms (alignment and rectify)}.
    """

    location: np.ndarray
    dimensions: np.ndarray
    rotation_y: np.ndarray
    alpha: np.ndarray
    corners: np.ndarray
    depth_coarse: np.ndarray
    aligned: np.ndarray
    status: np.ndarray
    align_status: np.ndarray
    timing_ms: dict = field(default_factory=dict)

    def __len__(self) -> int:
        return int(self.location.shape[0])

    @property
    def valid(self) -> np.ndarray:
        """(N,) bool: rows with a finite box (not ``invalid_input``, finite location and yaw)."""
        finite = np.all(np.isfinite(self.location), axis=1) & np.isfinite(self.rotation_y)
        return (self.status != STATUS_INVALID) & finite


def scale_along_ray(location: np.ndarray, z_new: np.ndarray, stereo: RectifiedStereo) -> np.ndarray:
    """Move (N, 3) points along the left camera's rays to depths (N,): the projection is kept."""
    left, _ = camera_offsets(stereo)
    loc = np.asarray(location, dtype=np.float64)
    scale = (np.asarray(z_new) + left.offset[2]) / (loc[:, 2] + left.offset[2])
    out = (loc + left.offset) * scale[:, None] - left.offset
    out[:, 2] = z_new
    return out


def estimate_objects(dets: Detections, stereo: RectifiedStereo, left_rgb: np.ndarray | None,
                     right_rgb: np.ndarray | None, *, align: bool = True,
                     image_size: tuple[int, int] | None = None,
                     estimator_options: EstimatorOptions = EstimatorOptions(),
                     alignment_options: AlignmentOptions = AlignmentOptions(),
                     z_init_m: np.ndarray | None = None, z_start_m: np.ndarray | None = None) -> Objects3D:
    """3D boxes for the detections ``dets`` of one stereo pair.

    left_rgb, right_rgb: (H, W, 3) uint8 RGB (may be None when ``align`` is False and
    ``image_size`` is given). image_size: (W, H), default the images' size.
    z_init_m: (N,) optional initial depth of the estimator; z_start_m: (N,) optional start depth of
    the alignment (default: the coarse depth). Both exist for the oracle check.
    """
    if image_size is None:
        if left_rgb is None:
            raise ShapeError("image_size is needed when no images are given")
        image_size = (int(left_rgb.shape[1]), int(left_rgb.shape[0]))
    if align and (left_rgb is None or right_rgb is None):
        raise ShapeError("alignment needs both images")
    if left_rgb is not None and right_rgb is not None and left_rgb.shape != right_rgb.shape:
        raise ShapeError(f"left and right images differ in shape: {left_rgb.shape} vs {right_rgb.shape}")
    n = len(dets)
    hwl = dets.dimensions.astype(np.float64)
    t0 = time.perf_counter()
    est = estimate_boxes(dets.boxes_left, dets.boxes_right, dets.keypoint_u, dets.keypoint_corner, hwl,
                         dets.alpha, stereo, image_size, z_init=z_init_m, options=estimator_options)
    t1 = time.perf_counter()
    location = est.location.copy()
    ry = est.rotation_y.copy()
    status = est.status.copy()
    aligned = np.zeros(n, dtype=bool)
    align_status = np.full(n, ALIGN_DISABLED if not align else ALIGN_SKIPPED, dtype=object)
    valid = est.status != STATUS_INVALID
    if align and valid.any():
        sel = np.flatnonzero(valid)
        start = None if z_start_m is None else np.asarray(z_start_m, dtype=np.float64)[sel]
        res = align_boxes(left_rgb, right_rgb, stereo, est.location[sel], hwl[sel], est.rotation_y[sel],
                          dets.boxes_left[sel], dets.boundary_u[sel], z_start_m=start, options=alignment_options)
        align_status[sel] = res.status
        done = sel[res.aligned]
        aligned[done] = True
        if done.size:
            z_al = res.depth_m[res.aligned]
            scaled = scale_along_ray(est.location[done], z_al, stereo)
            state0 = np.concatenate([scaled, est.rotation_y[done, None]], axis=1)
            d = dets[done]
            rect = estimate_boxes(d.boxes_left, d.boxes_right, d.keypoint_u, d.keypoint_corner, hwl[done],
                                  d.alpha, stereo, image_size, z_fixed=z_al, state_init=state0,
                                  options=estimator_options)
            good = rect.status == STATUS_OK
            location[done] = np.where(good[:, None], rect.location, scaled)
            ry[done] = np.where(good, rect.rotation_y, est.rotation_y[done])
            status[done] = np.where(good, rect.status, est.status[done])
    t2 = time.perf_counter()
    corners = corners_from_boxes(np.nan_to_num(location), hwl, np.nan_to_num(ry))
    corners = np.where(valid[:, None, None], corners, np.nan)
    return Objects3D(location=location, dimensions=hwl, rotation_y=ry,
                     alpha=alpha_from_ry(ry, location[:, 0], location[:, 2]), corners=corners,
                     depth_coarse=est.location[:, 2].copy(), aligned=aligned, status=status.astype(str),
                     align_status=align_status.astype(str),
                     timing_ms={"estimate": 1e3 * (t1 - t0), "align": 1e3 * (t2 - t1)})
