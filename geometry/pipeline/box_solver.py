"""The batched solve behind :func:`geometry.pipeline.estimator.estimate_boxes`.

The model of a posed box (x, y, z, theta) in the normalised coordinates of both cameras: which
corner each measurement slot sees (the box's extreme corners, or the keypoint's neighbours), the
residuals (N, 8) and their analytic Jacobian (N, 8, 4), and Levenberg-Marquardt with
correspondence passes (the correspondences re-read from the solved box where they changed); the
model and the LM loop run compiled, one object at a time (:mod:`geometry.pipeline.solver_kernels`).
The slots are those of the table in :mod:`geometry.pipeline.estimator`; a mask switches off
dropped slots.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from geometry.boxes3d import CORNER_SIGNS
from geometry.pipeline.cameras import NormalisedCamera
from geometry.pipeline.compiled import kernel_array
from geometry.pipeline.solver_kernels import extreme_rows, lm_rows, residual_rows

if TYPE_CHECKING:  # the options type only: estimator imports this module
    from geometry.pipeline.estimator import EstimatorOptions

NUM_MEASUREMENTS = 7
SLOT_NAMES = ("u_l", "v_t", "u_r", "v_b", "u_l_right", "u_r_right", "u_p", "alpha")  # residual slots

_SX, _SY, _SZ = CORNER_SIGNS.T


def local_corners(hwl: np.ndarray) -> np.ndarray:
    """(N, 3) h w l -> (N, 8, 3) corner offsets in the object frame (before yaw)."""
    h, w, l = hwl[:, 0:1], hwl[:, 1:2], hwl[:, 2:3]
    return np.stack([l / 2 * _SX, h * _SY, w / 2 * _SZ], axis=-1)


def _pose_corners(state: np.ndarray, local: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """State (N, 4) and local corners (N, 8, 3) -> corners (N, 8, 3) in rect and d(corner)/d(theta)."""
    c = np.cos(state[:, 3:4])
    s = np.sin(state[:, 3:4])
    a, b, d = local[..., 0], local[..., 1], local[..., 2]
    xyz = np.stack([state[:, 0:1] + c * a + s * d,
                    state[:, 1:2] + b,
                    state[:, 2:3] - s * a + c * d], axis=-1)
    dxyz_dtheta = np.stack([-s * a + c * d, np.zeros_like(a), -c * a - s * d], axis=-1)
    return xyz, dxyz_dtheta


def _project_norm(xyz: np.ndarray, offset: np.ndarray) -> np.ndarray:
    """(..., 3) rect points -> (..., 2) normalised image coordinates of one camera."""
    zc = xyz[..., 2] + offset[2]
    return np.stack([(xyz[..., 0] + offset[0]) / zc, (xyz[..., 1] + offset[1]) / zc], axis=-1)


def extreme_corners(state: np.ndarray, local: np.ndarray, left: NormalisedCamera, right: NormalisedCamera
                    ) -> np.ndarray:
    """(N, 6) int corner index of slots 0-5 for the box posed at ``state`` (its true extremes)."""
    return extreme_rows(kernel_array(state, np.float64), kernel_array(local, np.float64),
                        kernel_array(left.offset, np.float64), kernel_array(right.offset, np.float64))


_IS_RIGHT = np.array([False, False, False, False, True, True, False])


def residuals_and_jacobian(state: np.ndarray, local: np.ndarray, corner_idx: np.ndarray, dynamic: bool,
                            meas: np.ndarray, used: np.ndarray, use_alpha: np.ndarray, alpha: np.ndarray,
                            left: NormalisedCamera, right: NormalisedCamera, alpha_weight: float
                            ) -> tuple[np.ndarray, np.ndarray]:
    """Residuals (N, 8) and Jacobian (N, 8, 4) w.r.t. (x, y, z, theta); unused slots are zero.

    Slots 0-6 are the measurements (normalised coordinates), slot 7 the viewpoint residual.
    corner_idx: (N, 7) corner per slot; with ``dynamic`` slots 0-5 use the extreme corners of the
    box posed at ``state`` instead (the exact "box = extent of the projected corners" model).
    meas: (N, 7) normalised measurements.
    """
    if dynamic:
        corner_idx = corner_idx.copy()
        corner_idx[:, :6] = extreme_corners(state, local, left, right)
    sel = local[np.arange(local.shape[0])[:, None], corner_idx]  # (N, 7, 3) object-frame corners
    f64 = np.float64
    return residual_rows(kernel_array(state, f64), kernel_array(sel, f64), kernel_array(meas, f64),
                         _slot_mask(used, use_alpha), kernel_array(alpha, f64),
                         kernel_array(_slot_offsets(left, right), f64), float(alpha_weight))


def _slot_mask(used: np.ndarray, use_alpha: np.ndarray) -> np.ndarray:
    """(N, 8) float: 1 for the residual slots that take part."""
    mask = np.empty((used.shape[0], NUM_MEASUREMENTS + 1))
    mask[:, :7] = used
    mask[:, 7] = use_alpha
    return mask


def _slot_offsets(left: NormalisedCamera, right: NormalisedCamera) -> np.ndarray:
    """(7, 3): the camera offset of each measurement slot."""
    return np.where(_IS_RIGHT[:, None], right.offset[None, :], left.offset[None, :])


def _levenberg_marquardt(state: np.ndarray, active: np.ndarray, free: np.ndarray, corner_idx: np.ndarray,
                         dynamic: bool, args: tuple, options: EstimatorOptions
                         ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """LM per row. state (N, 4); active (N,) bool rows to solve; free (4,) bool state components;
    ``dynamic``: slots 0-5 re-read from the posed box's extreme corners at every evaluation.

    Returns the new state, converged (N,) bool and the iterations (N,) int spent.
    """
    local, meas, used, use_alpha, alpha, left, right, weight = args
    f64 = np.float64
    return lm_rows(np.array(state, dtype=f64, order="C"), kernel_array(active, np.bool_),
                   kernel_array(free, np.bool_), kernel_array(local, f64),
                   kernel_array(corner_idx, np.int64), bool(dynamic),
                   kernel_array(meas, f64), _slot_mask(used, use_alpha),
                   kernel_array(alpha, f64), kernel_array(_slot_offsets(left, right), f64),
                   kernel_array(left.offset, f64), kernel_array(right.offset, f64), float(weight),
                   int(options.max_iterations), float(options.step_tolerance), float(options.cost_rtol))


def near_ties(state: np.ndarray, local: np.ndarray, left: NormalisedCamera, right: NormalisedCamera,
              tol: float) -> np.ndarray:
    """(N,) bool: some box edge of the posed box has a runner-up corner within ``tol`` (normalised).

    Only bottom corners are compared for u (a top corner has its bottom corner's u) and only the
    corners of the edge's own level for v.
    """
    xyz, _ = _pose_corners(state, local)
    gaps = []
    for uv, axis, sl in ((_project_norm(xyz, left.offset), 0, slice(0, 4)),
                         (_project_norm(xyz, right.offset), 0, slice(0, 4)),
                         (_project_norm(xyz, left.offset), 1, slice(0, 4)),
                         (_project_norm(xyz, left.offset), 1, slice(4, 8))):
        vals = np.sort(uv[:, sl, axis], axis=1)
        gaps.append(np.minimum(vals[:, 1] - vals[:, 0], vals[:, -1] - vals[:, -2]))
    return np.min(np.stack(gaps, axis=1), axis=1) < tol


def take_rows(args: tuple, rows: np.ndarray) -> tuple:
    local, meas, used, use_alpha, alpha, left, right, weight = args
    return (local[rows], meas[rows], used[rows], use_alpha[rows], alpha[rows], left, right, weight)


def solve(state: np.ndarray, active: np.ndarray, has_kp: np.ndarray, kp_corner: np.ndarray,
           free: np.ndarray, args: tuple, options: EstimatorOptions
           ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """One start: correspondences from the keypoint or the posed box, LM, then polish passes.

    Returns state (N, 4), converged (N,), iterations (N,), final cost (N,), corners (N, 7).
    """
    local, left, right = args[0], args[5], args[6]
    n = state.shape[0]
    corner_idx = np.zeros((n, NUM_MEASUREMENTS), dtype=np.int64)
    corner_idx[:, :6] = extreme_corners(state, local, left, right)
    # Corner k inside the box: its neighbours are the extremes, k+1 on the left and k-1 on the
    # right in both images (corners 0-3 run clockwise seen from above), and k is the lowest.
    k = kp_corner
    for slot, corner in ((0, (k + 1) % 4), (4, (k + 1) % 4), (2, (k + 3) % 4), (5, (k + 3) % 4), (3, k)):
        corner_idx[:, slot] = np.where(has_kp, corner, corner_idx[:, slot])
    corner_idx[:, 6] = k
    used = args[2]
    # Pass 0 keeps these correspondences; later passes polish with the exact extent model
    # (correspondences re-read from the box at every evaluation), where they turned out wrong.
    state, converged, total_iters = _levenberg_marquardt(state, active, free, corner_idx, False, args, options)
    for _pass in range(options.correspondence_passes):
        new_idx = corner_idx.copy()
        new_idx[:, :6] = extreme_corners(state, local, left, right)
        changed = np.any((new_idx != corner_idx) & used, axis=1) & active
        if not changed.any():
            break
        state, conv, iters = _levenberg_marquardt(state, changed, free, new_idx, True, args, options)
        corner_idx = np.where(changed[:, None], new_idx, corner_idx)
        converged = np.where(changed, conv, converged)
        total_iters += iters
    corner_idx[:, :6] = extreme_corners(state, local, left, right)
    res, _ = residuals_and_jacobian(state, local, corner_idx, False, *args[1:])
    cost = np.einsum("ni,ni->n", res, res)
    return state, converged, total_iters, np.where(active, cost, np.inf), corner_idx
