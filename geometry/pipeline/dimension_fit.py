"""Width and length from the image extents of an aligned box (docs/GEOMETRY.md section 1c).

The network's width and length are nearly its class means (on the synthetic validation scenes
the 2.1.0 model's length correlates 0.08 with the truth, its height 0.89): a normalised RoI crop
shows proportions, not sizes. Once the dense alignment has put the visible corner at the right
depth, the images measure both: seen from the camera, the perspective keypoint's bottom corner
``k`` splits the left box into the two visible faces, so the box's outer edges ``u_l`` / ``u_r``
(in both images) fix how far the faces reach from that corner, i.e. yaw, width and length
together. This module solves that small problem per object, batched:

- unknowns ``(X_k, theta, log w, log l)``: corner ``k``'s lateral position, the yaw and the two
  dimensions; corner ``k``'s depth ``Z_k`` and the height stay those of the aligned box;
- residuals (pixels): the outer u edges of the left and right boxes that were measured (not
  truncated), the keypoint's u, and one prior term per dimension,
  ``prior_px * log(d / d_network) / relative_std`` (a network value ``relative_std`` off costs as
  much as a ``prior_px`` edge error), so that a face seen edge-on (whose extent the images do not
  measure) keeps the network's value;
- Levenberg-Marquardt with a forward-difference Jacobian; the edge correspondences are re-read
  from the posed box at every evaluation (the extreme corners), as in the estimator's exact model
  (compiled: :mod:`geometry.pipeline.solver_kernels`).

Only objects with a perspective keypoint take part (without one, one face is seen and its
neighbour's extent is not measured). The result is clipped to ``max_sigma`` relative standard
deviations of the network's value; :func:`geometry.pipeline.objects3d.estimate_objects` then solves the
object again (estimator, alignment, rectify) with the new width and length.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from geometry.calib import RectifiedStereo
from geometry.pipeline.cameras import camera_offsets
from geometry.pipeline.compiled import kernel_array
from geometry.pipeline.solver_kernels import fit_rows
from geometry.shapes import check_shape

@dataclass(frozen=True)
class DimensionFitOptions:
    """enabled: False keeps the network's dimensions (e.g. when they are the ground truth).
    prior_px: the pixels of edge residual that one ``relative_std`` of dimension change costs.
    relative_std_wl: relative spread of width and length of a class around its mean (KITTI Car
        labels: 0.10 / 1.63 m and 0.43 / 3.88 m).
    edge_noise_reference_px: box height (pixels) above which the edge and keypoint residuals
        count less against the prior, as ``sqrt(reference / height)``: a network's box edge error
        grows with the box (docs/GEOMETRY.md 1c); None: every box alike (exact edges).
    max_sigma: the refined value stays within this many relative spreads of the network's.
    max_iterations: Levenberg-Marquardt iterations.
    keypoint_conflict_px: the estimator's keypoint conflict threshold in the second solve with the
        fitted dimensions (``EstimatorOptions.keypoint_conflict_px`` in the first): looser, since a
        keypoint that contradicted the network's dimensions may fit the refitted ones, yet finite, so
        that a keypoint on a wrong corner is still dropped."""

    enabled: bool = True
    prior_px: float = 8.0
    relative_std_wl: tuple[float, float] = (0.06, 0.11)
    edge_noise_reference_px: float | None = 40.0
    max_sigma: float = 3.0
    max_iterations: int = 20
    keypoint_conflict_px: float = 4.0


@dataclass(frozen=True)
class DimensionFit:
    """dimensions: (N, 3) h w l metres (h and the rows that did not take part unchanged);
    fitted: (N,) bool, the rows whose width and length come from the fit."""

    dimensions: np.ndarray
    fitted: np.ndarray


def fit_dimensions(boxes_left: np.ndarray, boxes_right: np.ndarray, keypoint_u: np.ndarray,
                   keypoint_corner: np.ndarray, edges_used: np.ndarray, corner_xz: np.ndarray,
                   rotation_y: np.ndarray, dimensions_hwl: np.ndarray, stereo: RectifiedStereo,
                   options: DimensionFitOptions = DimensionFitOptions()) -> DimensionFit:
    """Refine width and length of N aligned boxes from their image extents.

    boxes_left, boxes_right: (N, 4) projected-box pixels (x1 y1 x2 y2). keypoint_u: (N,) pixels;
    keypoint_corner: (N,) int, the bottom corner 0-3 it names (-1: none: the row does not take
    part). edges_used: (N, 6) bool, the estimator's measured edges (x1 y1 x2 y2 of the left box,
    x1 x2 of the right). corner_xz: (N, 2) rect x and z of that corner on the aligned box.
    rotation_y: (N,) the aligned box's yaw (the start). dimensions_hwl: (N, 3) the network's.
    """
    hwl = np.asarray(dimensions_hwl, dtype=np.float64)
    n = hwl.shape[0]
    check_shape(hwl, (n, 3), "dimensions_hwl")
    bl, br = np.asarray(boxes_left, np.float64), np.asarray(boxes_right, np.float64)
    check_shape(bl, (n, 4), "boxes_left")
    check_shape(br, (n, 4), "boxes_right")
    k = np.asarray(keypoint_corner, dtype=np.int64)
    used = np.asarray(edges_used, dtype=bool)
    xz = np.asarray(corner_xz, np.float64)
    ku = np.asarray(keypoint_u, np.float64)
    take = ((k >= 0) & (k <= 3) & np.isfinite(ku) & np.all(np.isfinite(xz), axis=1)
            & np.isfinite(rotation_y) & np.all(hwl > 0, axis=1))
    out = hwl.copy()
    fitted = np.zeros(n, dtype=bool)
    if not options.enabled or not take.any():
        return DimensionFit(out, fitted)
    rows = np.flatnonzero(take)
    left, right = camera_offsets(stereo)
    offsets = np.stack([left.offset, right.offset])
    fx, cx = np.array([left.fx, right.fx]), np.array([left.cx, right.cx])
    prior = np.log(hwl[rows, 1:])
    prior_scale = options.prior_px / np.asarray(options.relative_std_wl, dtype=np.float64)[None, :]
    if options.edge_noise_reference_px is not None:
        height = bl[rows, 3] - bl[rows, 1]
        prior_scale = prior_scale * np.sqrt(np.maximum(height / options.edge_noise_reference_px, 1.0))[:, None]
    meas = np.stack([bl[rows, 0], bl[rows, 2], br[rows, 0], br[rows, 2], ku[rows]], axis=1)
    mask = np.concatenate([used[rows][:, [0, 2, 4, 5]], np.ones((rows.size, 1), dtype=bool)], axis=1)
    args = (prior, meas, mask.astype(np.float64), k[rows], xz[rows, 1], offsets, fx, cx, prior_scale)
    params = np.concatenate([xz[rows, 0:1], np.asarray(rotation_y, np.float64)[rows, None], prior], axis=1)
    params = _levenberg_marquardt(params, args, options.max_iterations)
    bound = options.max_sigma * np.asarray(options.relative_std_wl)
    log_wl = np.clip(params[:, 2:], prior - bound, prior + bound)
    ok = np.all(np.isfinite(log_wl), axis=1)
    out[rows[ok], 1:] = np.exp(log_wl[ok])
    fitted[rows[ok]] = True
    return DimensionFit(out, fitted)


_STEP = np.array([1e-4, 1e-5, 1e-5, 1e-5])  # forward-difference steps: metres, radians, log units


def _levenberg_marquardt(params: np.ndarray, args: tuple, max_iterations: int) -> np.ndarray:
    """LM per row on the fit's residuals (N objects, 4 unknowns each), compiled
    (:func:`geometry.pipeline.solver_kernels.fit_rows`)."""
    prior, meas, mask, corner, z_corner, offsets, fx, cx, prior_scale = args
    c = kernel_array
    f64 = np.float64
    return fit_rows(np.array(params, dtype=f64, order="C"), c(prior, f64), c(meas, f64), c(mask, f64), c(corner, np.int64),
                    c(z_corner, f64), c(offsets, f64), c(fx, f64), c(cx, f64),
                    np.array(np.broadcast_to(prior_scale, prior.shape), dtype=f64, order="C"), _STEP, int(max_iterations))
