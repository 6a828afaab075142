"""The 3D box estimator (paper section 4; docs/GEOMETRY.md section 1), batched over objects.

State per object: ``(x, y, z, theta)``: the KITTI bottom centre in ``rect`` (metres) and the yaw
``rotation_y`` (radians). Seven measurements per object, in normalised image coordinates
(``(u - cx) / fx``, ``(v - cy) / fy``, each camera with its own ``cx``), plus the viewpoint:

====  =====================  ===============================================
slot  measurement            model
====  =====================  ===============================================
0     ``u_l``  left box x1    u of the corner that is leftmost in the left image
1     ``v_t``  left box y1    v of the top corner that is highest in the left image
2     ``u_r``  left box x2    u of the corner that is rightmost in the left image
3     ``v_b``  left box y2    v of the bottom corner that is lowest in the left image
4     ``u'_l`` right box x1   as slot 0, in the right image
5     ``u'_r`` right box x2   as slot 2, in the right image
6     ``u_p``  keypoint u     u of the keypoint's bottom corner, left image
7     viewpoint ``alpha``     ``alpha_weight * wrap(theta - arctan2(x, z) - alpha)``, used where the
                              geometry leaves theta unobservable (no keypoint, or no more
                              measurements than unknowns)
====  =====================  ===============================================

Residuals are (N, 8), the analytic Jacobian (N, 8, 4), one batched solve per LM iteration; a
mask switches off dropped slots.

Both cameras are modelled with their full projection matrices: P2 = K [I | t2] is not a pure
intrinsic matrix in KITTI, so the normalised projection of a point X is
``(X + o) / (Z + o_z)`` with each camera's own offset ``o`` (see :func:`camera_offsets`).

Correspondences (which box corner each edge measures) come from the perspective keypoint when
there is one (corner ``k`` lies inside the box, so the leftmost/rightmost corners are its
neighbours ``k+1`` / ``k-1`` (mod 4) and the lowest bottom corner is ``k``), otherwise from the
viewpoint: the box posed at the initial guess with ``theta = alpha + arctan2(x, z)``, its
extreme corners read off. After Levenberg-Marquardt converges, the correspondences are re-read
from the solved box and, where any active one changed (an edge-on face, a keypoint that
disagrees with the boxes), the solve is repeated from there, so exact measurements give the exact
pose.

Keypoint "none": ``keypoint_corner`` outside 0-3, a non-finite ``keypoint_u``, a ``keypoint_u``
within ``keypoint_edge_margin_px`` of either left-box edge (a bottom corner that projects on the
box edge is a boundary corner, not a perspective keypoint: it carries no information beyond the
edge itself), or a ``keypoint_score`` (the network's softmax probability, when it exports one)
below ``keypoint_min_score`` (the head always names some corner, also for a one-face view that
has none). A keypoint that contradicts the boxes is dropped after the fact: every object with a
keypoint is also solved without it, and where the keypoint solve leaves the box edges more than
``keypoint_conflict_px`` worse (RMS over the used box slots), the keypoint-free solve is kept.

Truncation: a u edge within ``truncation_margin_u_px`` (20 px) and a v edge within
``truncation_margin_v_px`` (10 px) of its image's border is dropped (its measurement slot is
masked out): the margins of the original implementation, wide enough for a regressed edge that
stops a few pixels short of the border it was clipped at. The initial depth then comes from the
disparity of an edge that is measured in both images, not from the box centres.
"""

from __future__ import annotations

from dataclasses import dataclass, fields, replace

import numpy as np

from geometry.boxes3d import CORNER_SIGNS, alpha_from_ry, corners_from_boxes, wrap_angle
from geometry.calib import RectifiedStereo
from geometry.shapes import check_shape

NUM_MEASUREMENTS = 7
SLOT_NAMES = ("u_l", "v_t", "u_r", "v_b", "u_l_right", "u_r_right", "u_p", "alpha")  # residual slots

STATUS_OK = "ok"
STATUS_NOT_CONVERGED = "not_converged"
STATUS_INVALID = "invalid_input"
KEYPOINT_CONFLICT = "keypoint contradicts the boxes: solved without it"
KEYPOINT_GATED = "keypoint score below the gate: solved without it"

_SX, _SY, _SZ = CORNER_SIGNS.T


@dataclass(frozen=True)
class EstimatorOptions:
    """Solver settings.

    truncation_margin_u_px, truncation_margin_v_px: a u (x1, x2) / v (y1, y2) box edge this close to
        its image's border (pixels) is treated as truncated.
    keypoint_edge_margin_px: a keypoint u this close to a left-box edge counts as no keypoint.
    keypoint_min_score: a keypoint whose ``keypoint_score`` is below this counts as no keypoint
        (NaN scores, from graphs without that output, pass).
    keypoint_conflict_px: drop a keypoint whose solve fits the box edges this much worse (RMS,
        pixels) than the solve without it; ``inf`` disables the check.
    alpha_weight: normalised-coordinate residual per radian of viewpoint error (0.05 ~ 36 px/rad at
        KITTI's focal length: a 0.1 rad viewpoint error weighs like a 3.6 px edge error).
    max_iterations: Levenberg-Marquardt iterations per pass; correspondence_passes: how many times
        the correspondences may be re-read from the solved box.
    step_tolerance: convergence when the update is below this (metres and radians), or when an
        accepted step lowers the cost by less than ``cost_rtol`` of it.
    tie_px: objects without keypoint whose solved box has two corners this close (pixels) at one
        edge are solved again from two other yaws (see ``estimate_boxes``).
    use_right_box: False drops slots 4 and 5 (monocular estimate; used to measure what the right
        box adds).
    """

    truncation_margin_u_px: float = 20.0
    truncation_margin_v_px: float = 10.0
    keypoint_edge_margin_px: float = 2.0
    keypoint_min_score: float = 0.2
    keypoint_conflict_px: float = 1.5
    tie_px: float = 1.5
    alpha_weight: float = 0.05
    max_iterations: int = 30
    correspondence_passes: int = 1
    step_tolerance: float = 1e-7
    cost_rtol: float = 1e-7
    use_right_box: bool = True


@dataclass(frozen=True)
class BoxEstimate:
    """Estimator output for N objects (float64 unless said otherwise).

    location: (N, 3) bottom centre in ``rect``, metres. rotation_y, alpha: (N,) radians (alpha is
    recomputed from the solved pose). corners: (N, 8, 3) in ``rect``, boxes3d order.
    status: (N,) str, ``"ok"``, ``"not_converged"`` or ``"invalid_input"``; reason: (N,) str, why
    (empty when ok). used: (N, 7) bool, the measurement slots 0-6 that took part.
    use_alpha: (N,) bool, whether the viewpoint residual (slot 7) took part.
    has_keypoint: (N,) bool after the "none" rule and the conflict check.
    keypoint_conflict: (N,) bool, a keypoint that passed the "none" rule but was dropped because it
    contradicts the boxes (``reason`` says so too).
    rms_px: (N,) root-mean-square residual of the active box/keypoint slots, in pixels.
    box_rms_px: (N,) the same over the used box slots 0-5 only.
    iterations: (N,) int, LM iterations spent (all passes).
    Rows with status ``invalid_input`` hold NaN poses.
    """

    location: np.ndarray
    rotation_y: np.ndarray
    alpha: np.ndarray
    corners: np.ndarray
    status: np.ndarray
    reason: np.ndarray
    used: np.ndarray
    use_alpha: np.ndarray
    has_keypoint: np.ndarray
    rms_px: np.ndarray
    iterations: np.ndarray
    box_rms_px: np.ndarray | None = None
    keypoint_conflict: np.ndarray | None = None

    def take(self, rows: np.ndarray) -> "BoxEstimate":
        """The rows ``rows`` (an index array or a boolean mask) of every field."""
        return BoxEstimate(**{f.name: None if getattr(self, f.name) is None else getattr(self, f.name)[rows]
                              for f in fields(self)})


@dataclass(frozen=True)
class _Camera:
    """One rectified camera as seen by the estimator: normalisation and its offset in ``rect``."""

    fx: float
    fy: float
    cx: float
    cy: float
    offset: np.ndarray  # (3,): normalised projection is (X + ox, Y + oy) / (Z + oz)


def camera_offsets(stereo: RectifiedStereo) -> tuple[_Camera, _Camera]:
    """The left and right cameras of ``stereo`` with their ``rect``-frame offsets.

    For P = [[fx, 0, cx, t0], [0, fy, cy, t1], [0, 0, 1, t2]], the pixel of X is
    ``u = (fx X + cx Z + t0) / (Z + t2)``, so ``(u - cx) / fx = (X + (t0 - cx t2) / fx) / (Z + t2)``.
    """
    cams = []
    for P in (stereo.P2, stereo.P3):
        fx, fy, cx, cy = P[0, 0], P[1, 1], P[0, 2], P[1, 2]
        t = P[:, 3]
        cams.append(_Camera(float(fx), float(fy), float(cx), float(cy),
                            np.array([(t[0] - cx * t[2]) / fx, (t[1] - cy * t[2]) / fy, t[2]])))
    return cams[0], cams[1]


def _local_corners(hwl: np.ndarray) -> np.ndarray:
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


def _extreme_corners(state: np.ndarray, local: np.ndarray, left: _Camera, right: _Camera) -> np.ndarray:
    """(N, 6) int corner index of slots 0-5 for the box posed at ``state`` (its true extremes).

    The arithmetic of :func:`_pose_corners` and :func:`_project_norm` (the same values), without the
    stacked arrays and the derivative: it runs at every evaluation of the exact extent model."""
    c = np.cos(state[:, 3:4])
    s = np.sin(state[:, 3:4])
    a, d = local[..., 0], local[..., 2]
    x = state[:, 0:1] + c * a + s * d
    z = state[:, 2:3] - s * a + c * d
    z_l = z + left.offset[2]
    u_l = (x + left.offset[0]) / z_l
    v_l = (state[:, 1:2] + local[..., 1] + left.offset[1]) / z_l
    u_r = (x + right.offset[0]) / (z + right.offset[2])
    out = np.empty((state.shape[0], 6), dtype=np.int64)
    out[:, 0] = np.argmin(u_l, 1)
    out[:, 1] = 4 + np.argmin(v_l[:, 4:], 1)
    out[:, 2] = np.argmax(u_l, 1)
    out[:, 3] = np.argmax(v_l[:, :4], 1)
    out[:, 4] = np.argmin(u_r, 1)
    out[:, 5] = np.argmax(u_r, 1)
    return out


_EYE4 = np.eye(4)
_IS_RIGHT = np.array([False, False, False, False, True, True, False])
_IS_V = np.array([False, True, False, True, False, False, False])
_V_F = _IS_V.astype(np.float64)
_U_F = 1.0 - _V_F


def _residuals_and_jacobian(state: np.ndarray, local: np.ndarray, corner_idx: np.ndarray, dynamic: bool,
                            meas: np.ndarray, used: np.ndarray, use_alpha: np.ndarray, alpha: np.ndarray,
                            left: _Camera, right: _Camera, alpha_weight: float
                            ) -> tuple[np.ndarray, np.ndarray]:
    """Residuals (N, 8) and Jacobian (N, 8, 4) w.r.t. (x, y, z, theta); unused slots are zero.

    Slots 0-6 are the measurements (normalised coordinates), slot 7 the viewpoint residual.
    corner_idx: (N, 7) corner per slot; with ``dynamic`` slots 0-5 use the extreme corners of the
    box posed at ``state`` instead (the exact "box = extent of the projected corners" model).
    meas: (N, 7) normalised measurements.
    """
    if dynamic:
        corner_idx = corner_idx.copy()
        corner_idx[:, :6] = _extreme_corners(state, local, left, right)
    sel = local[np.arange(local.shape[0])[:, None], corner_idx]  # (N, 7, 3) object-frame corners
    return _residuals_at(state, sel, meas, _slot_mask(used, use_alpha), alpha, _slot_offsets(left, right),
                         alpha_weight)


def _slot_mask(used: np.ndarray, use_alpha: np.ndarray) -> np.ndarray:
    """(N, 8) float: 1 for the residual slots that take part."""
    mask = np.empty((used.shape[0], NUM_MEASUREMENTS + 1))
    mask[:, :7] = used
    mask[:, 7] = use_alpha
    return mask


def _slot_offsets(left: _Camera, right: _Camera) -> np.ndarray:
    """(7, 3): the camera offset of each measurement slot."""
    return np.where(_IS_RIGHT[:, None], right.offset[None, :], left.offset[None, :])


def _residuals_at(state: np.ndarray, sel: np.ndarray, meas: np.ndarray, mask: np.ndarray, alpha: np.ndarray,
                  offs: np.ndarray, alpha_weight: float) -> tuple[np.ndarray, np.ndarray]:
    """:func:`_residuals_and_jacobian` with the slots' object-frame corners ``sel`` (N, 7, 3), the
    slot mask (N, 8) and offsets (7, 3) given (fixed during a solve with fixed correspondences)."""
    n = state.shape[0]
    a, b, d = sel[..., 0], sel[..., 1], sel[..., 2]
    c = np.cos(state[:, 3:4])
    s = np.sin(state[:, 3:4])
    # X = x + c a + s d, Z = z - s a + c d, so dX/dtheta = Z - z and dZ/dtheta = -(X - x).
    x_rel = a * c + d * s
    z_rel = d * c - a * s
    dx_dtheta, dz_dtheta = z_rel, -x_rel
    inv_z = 1.0 / (state[:, 2:3] + z_rel + offs[:, 2])
    # u slots: (x + X_rel + o_x) / Z, v slots: (y + b + o_y) / Z, each slot computing only its own
    num = np.where(_IS_V, state[:, 1:2] + b, state[:, 0:1] + x_rel)
    pred = (num + np.where(_IS_V, offs[:, 1], offs[:, 0])) * inv_z
    jac = np.empty((n, NUM_MEASUREMENTS + 1, 4))
    # du/dx = 1/Z, du/dz = -u/Z, du/dtheta = (dX - u dZ)/Z; dv/dy = 1/Z, dv/dz = -v/Z, dv/dtheta = -v dZ/Z
    jac[:, :7, 0] = inv_z * _U_F
    jac[:, :7, 1] = inv_z * _V_F
    jac[:, :7, 2] = -pred * inv_z
    jac[:, :7, 3] = (dx_dtheta * _U_F - pred * dz_dtheta) * inv_z
    res = np.empty((n, NUM_MEASUREMENTS + 1))
    res[:, :7] = pred - meas
    # Slot 7: the viewpoint residual alpha_pred - alpha, wrapped to [-pi, pi).
    x, z = state[:, 0], state[:, 2]
    r2 = x * x + z * z
    res[:, 7] = alpha_weight * wrap_angle(state[:, 3] - np.arctan2(x, z) - alpha)
    jac[:, 7, 0] = -alpha_weight * z / r2
    jac[:, 7, 1] = 0.0
    jac[:, 7, 2] = alpha_weight * x / r2
    jac[:, 7, 3] = alpha_weight
    return res * mask, jac * mask[..., None]


def _levenberg_marquardt(state: np.ndarray, active: np.ndarray, free: np.ndarray, corner_idx: np.ndarray,
                         dynamic: bool, args: tuple, options: EstimatorOptions
                         ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Batched LM. state (N, 4); active (N,) bool rows to solve; free (4,) bool state components.

    Returns the new state, converged (N,) bool and the iterations (N,) int spent.
    """
    n = state.shape[0]
    local, left = args[0], args[5]
    rest = args[1:]
    state = state.copy()
    lam = np.full(n, 1e-5)  # near Gauss-Newton: the start is usually in the quadratic basin
    converged = np.zeros(n, dtype=bool)
    iters = np.zeros(n, dtype=np.int64)
    fixed_diag = np.diag((~free).astype(np.float64))  # pins fixed components: their step is 0
    # the slot mask and offsets are the same at every evaluation, and with fixed correspondences
    # (not ``dynamic``) so are the slots' corners
    meas, used, use_alpha, alpha, _, right, weight = rest
    mask, offs = _slot_mask(used, use_alpha), _slot_offsets(left, right)
    rows = np.arange(n)[:, None]
    if dynamic:
        idx = corner_idx.copy()

        def model(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            idx[:, :6] = _extreme_corners(x, local, left, right)
            return _residuals_at(x, local[rows, idx], meas, mask, alpha, offs, weight)
    else:
        sel = local[rows, corner_idx]

        def model(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            return _residuals_at(x, sel, meas, mask, alpha, offs, weight)
    res, jac = model(state)
    cost = np.einsum("ni,ni->n", res, res)
    running = active.copy()
    all_free = bool(free.all())
    for _ in range(options.max_iterations):
        if not running.any():
            break
        jac_f = jac if all_free else jac * free
        jac_t_f = jac_f.transpose(0, 2, 1)
        jtj = jac_t_f @ jac_f
        jtr = (jac_t_f @ res[..., None])[..., 0]
        diag = np.einsum("nkk->nk", jtj)
        damp = lam[:, None] * np.maximum(diag, 1e-12)
        a = jtj + damp[:, :, None] * _EYE4 + fixed_diag
        step = -np.linalg.solve(a, jtr[..., None])[..., 0]
        step = np.where(running[:, None], step, 0.0)
        trial = state + step
        trial[:, 3] = wrap_angle(trial[:, 3])
        res_t, jac_t = model(trial)
        cost_t = np.einsum("ni,ni->n", res_t, res_t)
        better = running & np.isfinite(cost_t) & (cost_t <= cost) & (trial[:, 2] + left.offset[2] > 0.1)
        state = np.where(better[:, None], trial, state)
        res = np.where(better[:, None], res_t, res)
        jac = np.where(better[:, None, None], jac_t, jac)
        small = np.max(np.abs(step), axis=1) < options.step_tolerance
        flat = better & (cost - cost_t <= options.cost_rtol * cost)
        converged |= running & (small | flat | (better & (cost_t < 1e-30)))
        lam = np.where(better, lam * 0.1, lam * 10.0)
        # A damping this large means no descent direction is left: the cost is at its minimum.
        converged |= running & (lam > 1e10)
        iters += running
        cost = np.where(better, cost_t, cost)
        running &= ~converged
    return state, converged, iters


def _near_ties(state: np.ndarray, local: np.ndarray, left: _Camera, right: _Camera, tol: float) -> np.ndarray:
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


def _take_args(args: tuple, rows: np.ndarray) -> tuple:
    local, meas, used, use_alpha, alpha, left, right, weight = args
    return (local[rows], meas[rows], used[rows], use_alpha[rows], alpha[rows], left, right, weight)


def _solve(state: np.ndarray, active: np.ndarray, has_kp: np.ndarray, kp_corner: np.ndarray,
           free: np.ndarray, args: tuple, options: EstimatorOptions
           ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """One start: correspondences from the keypoint or the posed box, LM, then polish passes.

    Returns state (N, 4), converged (N,), iterations (N,), final cost (N,), corners (N, 7).
    """
    local, left, right = args[0], args[5], args[6]
    n = state.shape[0]
    corner_idx = np.zeros((n, NUM_MEASUREMENTS), dtype=np.int64)
    corner_idx[:, :6] = _extreme_corners(state, local, left, right)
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
        new_idx[:, :6] = _extreme_corners(state, local, left, right)
        changed = np.any((new_idx != corner_idx) & used, axis=1) & active
        if not changed.any():
            break
        state, conv, iters = _levenberg_marquardt(state, changed, free, new_idx, True, args, options)
        corner_idx = np.where(changed[:, None], new_idx, corner_idx)
        converged = np.where(changed, conv, converged)
        total_iters += iters
    corner_idx[:, :6] = _extreme_corners(state, local, left, right)
    res, _ = _residuals_and_jacobian(state, local, corner_idx, False, *args[1:])
    cost = np.einsum("ni,ni->n", res, res)
    return state, converged, total_iters, np.where(active, cost, np.inf), corner_idx


def _as_float(arr: np.ndarray, spec: tuple, name: str) -> np.ndarray:
    out = np.asarray(arr, dtype=np.float64)
    check_shape(out, spec, name)
    return out


_INPUT_SHAPES = {"boxes_left": (4,), "boxes_right": (4,), "keypoint_u": (), "dimensions_hwl": (3,),
                 "alpha_rad": (), "z_init": (), "z_fixed": (), "state_init": (4,)}


def estimate_boxes(boxes_left: np.ndarray, boxes_right: np.ndarray, keypoint_u: np.ndarray,
                   keypoint_corner: np.ndarray, dimensions_hwl: np.ndarray, alpha_rad: np.ndarray,
                   stereo: RectifiedStereo, image_size: tuple[int, int], *,
                   z_init: np.ndarray | None = None, z_fixed: np.ndarray | None = None,
                   state_init: np.ndarray | None = None, keypoint_score: np.ndarray | None = None,
                   options: EstimatorOptions = EstimatorOptions()) -> BoxEstimate:
    """Solve N 3D boxes from their stereo boxes, keypoints, dimensions and viewpoints.

    boxes_left, boxes_right: (N, 4) pixels of the left / right image, x1 y1 x2 y2.
    keypoint_u: (N,) left-image pixels (NaN = none); keypoint_corner: (N,) int, bottom corner 0-3 of
        :mod:`geometry.boxes3d` (-1 = none). dimensions_hwl: (N, 3) metres. alpha_rad: (N,) viewpoint.
    image_size: (W, H) of both images, for the truncation test.
    z_init: (N,) metres, optional initial depth (default: from the box disparity).
    z_fixed: (N,) metres: solve x, y, theta only with z held (the "rectify" step after alignment).
    state_init: (N, 4) optional full initial state (x, y, z, theta), e.g. the scaled aligned box.
    keypoint_score: (N,) optional confidence of each keypoint (NaN or None = unknown: not gated).
    """
    n = np.shape(boxes_left)[0] if np.ndim(boxes_left) == 2 else -1
    kp_c = np.asarray(keypoint_corner)
    gated = np.zeros(max(n, 0), dtype=bool)
    if keypoint_score is not None:
        score = _as_float(keypoint_score, (n,) if n >= 0 else ("N",), "keypoint_score")
        gated = (score < options.keypoint_min_score) & (kp_c >= 0)
        kp_c = np.where(gated, -1, kp_c)
    kw = dict(stereo=stereo, image_size=image_size, options=options)
    arrays = dict(boxes_left=boxes_left, boxes_right=boxes_right, keypoint_u=keypoint_u, keypoint_corner=kp_c,
                  dimensions_hwl=dimensions_hwl, alpha_rad=alpha_rad, z_init=z_init, z_fixed=z_fixed,
                  state_init=state_init)
    # The keypoint-free solves of the conflict check run in the same batch as the main solves: rows
    # are independent, and one LM loop instead of two halves the estimator's numpy calls. They are
    # needed where the keypoint survives the "none" rule: a subset of the rows with a corner 0-3
    # and a finite u, known before the solve.
    extra = np.zeros(0, dtype=np.int64)
    if n > 0 and np.isfinite(options.keypoint_conflict_px) and np.shape(keypoint_u) == (n,) and kp_c.shape == (n,):
        with np.errstate(invalid="ignore"):
            extra = np.flatnonzero((kp_c >= 0) & (kp_c <= 3) & np.isfinite(np.asarray(keypoint_u, dtype=np.float64)))
    if extra.size:
        for name, spec in _INPUT_SHAPES.items():
            if arrays[name] is not None:
                check_shape(np.asarray(arrays[name]), (n, *spec), name)
        arrays = {k: None if v is None else np.concatenate([np.asarray(v), np.asarray(v)[extra]])
                  for k, v in arrays.items()}
        arrays["keypoint_corner"][n:] = -1
    est_all = _estimate(**arrays, **kw)
    est = est_all.take(np.arange(n)) if extra.size else est_all
    est = replace(est, keypoint_conflict=np.zeros(len(est.status), dtype=bool),
                  reason=np.where(gated & (est.reason == ""), KEYPOINT_GATED, est.reason.astype(object)).astype(str))
    rows = np.flatnonzero(est.has_keypoint)
    if rows.size == 0 or not np.isfinite(options.keypoint_conflict_px):
        return est
    # The same objects without their keypoint: where the keypoint pulls the box off its own
    # edges by more than keypoint_conflict_px, it names the wrong corner or the wrong place.
    free = est_all.take(n + np.searchsorted(extra, rows))
    worse = (free.status == STATUS_OK) & ~(est.box_rms_px[rows] <= free.box_rms_px + options.keypoint_conflict_px)
    if not worse.any():
        return est
    out = {f.name: getattr(est, f.name).copy() for f in fields(est)}
    out["reason"] = out["reason"].astype(object)
    swap, src = rows[worse], free.take(worse)
    for f in fields(est):
        if f.name not in ("keypoint_conflict", "iterations"):
            out[f.name][swap] = getattr(src, f.name)
    out["iterations"][rows] += free.iterations
    out["keypoint_conflict"][swap] = True
    out["reason"][swap] = KEYPOINT_CONFLICT
    out["reason"] = out["reason"].astype(str)
    return BoxEstimate(**out)


def _estimate(boxes_left: np.ndarray, boxes_right: np.ndarray, keypoint_u: np.ndarray,
              keypoint_corner: np.ndarray, dimensions_hwl: np.ndarray, alpha_rad: np.ndarray,
              stereo: RectifiedStereo, image_size: tuple[int, int], *,
              z_init: np.ndarray | None, z_fixed: np.ndarray | None, state_init: np.ndarray | None,
              options: EstimatorOptions) -> BoxEstimate:
    """:func:`estimate_boxes` without the keypoint conflict check."""
    bl = _as_float(boxes_left, ("N", 4), "boxes_left")
    br = _as_float(boxes_right, ("N", 4), "boxes_right")
    n = bl.shape[0]
    kp_u = _as_float(keypoint_u, (n,), "keypoint_u")
    kp_c = np.asarray(keypoint_corner)
    check_shape(kp_c, (n,), "keypoint_corner")
    kp_c = np.where(np.isfinite(kp_c.astype(np.float64)), kp_c, -1).astype(np.int64)
    hwl = _as_float(dimensions_hwl, (n, 3), "dimensions_hwl")
    alpha = _as_float(alpha_rad, (n,), "alpha_rad")
    width, height = float(image_size[0]), float(image_size[1])
    left, right = camera_offsets(stereo)
    opt = options

    # --- validity ------------------------------------------------------------------------------
    reason = np.full(n, "", dtype=object)

    def flag(mask: np.ndarray, why: str) -> None:
        reason[mask & (reason == "")] = why

    flag(~np.all(np.isfinite(bl), 1) | ~np.all(np.isfinite(br), 1), "non-finite box")
    flag(~np.all(np.isfinite(hwl), 1) | ~np.isfinite(alpha), "non-finite dimensions or alpha")
    flag((bl[:, 2] <= bl[:, 0]) | (bl[:, 3] <= bl[:, 1]), "empty left box")
    flag((br[:, 2] <= br[:, 0]) | (br[:, 3] <= br[:, 1]), "empty right box")
    flag(np.any(hwl <= 0, axis=1), "non-positive dimensions")
    # --- truncation: edges near the border are not measurements ---------------------------------
    mu, mv = opt.truncation_margin_u_px, opt.truncation_margin_v_px
    used = np.ones((n, NUM_MEASUREMENTS), dtype=bool)
    used[:, 0] = bl[:, 0] > mu
    used[:, 1] = bl[:, 1] > mv
    used[:, 2] = bl[:, 2] < width - 1 - mu
    used[:, 3] = bl[:, 3] < height - 1 - mv
    used[:, 4] = (br[:, 0] > mu) & opt.use_right_box
    used[:, 5] = (br[:, 2] < width - 1 - mu) & opt.use_right_box
    # Disparity of an edge seen in both images; the box centres only when neither is (a box cut
    # by the border in one image and not the other has its centre moved by half the cut).
    d_pairs = np.stack([bl[:, 0] - br[:, 0], bl[:, 2] - br[:, 2]], axis=1)
    pair_ok = used[:, [0, 2]] & used[:, [4, 5]]
    d_centre = (bl[:, 0] + bl[:, 2] - br[:, 0] - br[:, 2]) / 2.0
    d_edges = np.sum(np.where(pair_ok, d_pairs, 0.0), axis=1) / np.maximum(pair_ok.sum(1), 1)
    disparity_px = np.where(pair_ok.any(1), d_edges, d_centre) - (left.cx - right.cx)
    if opt.use_right_box:
        flag(~(disparity_px > 0), "non-positive box disparity")
    if z_fixed is not None:
        z_fixed = _as_float(z_fixed, (n,), "z_fixed")
        flag(~(z_fixed > 0), "non-positive fixed depth")
    valid = reason == ""

    def safe(arr: np.ndarray, fill) -> np.ndarray:
        """Harmless finite values in invalid rows, so that the batch can run on all rows."""
        return np.where(valid.reshape(-1, *([1] * (arr.ndim - 1))), arr, fill)

    bl = safe(bl, np.array([0.0, 0.0, 10.0, 10.0]))
    br = safe(br, np.array([0.0, 0.0, 9.0, 10.0]))
    hwl = safe(hwl, 1.0)
    alpha = safe(alpha, 0.0)
    disparity_px = safe(disparity_px, 1.0)

    # --- measurements and masks -------------------------------------------------------------
    has_kp = (kp_c >= 0) & (kp_c <= 3) & np.isfinite(kp_u)
    has_kp &= (kp_u > bl[:, 0] + opt.keypoint_edge_margin_px) & (kp_u < bl[:, 2] - opt.keypoint_edge_margin_px)
    used = safe(used, True)
    meas = np.stack([(bl[:, 0] - left.cx) / left.fx, (bl[:, 1] - left.cy) / left.fy,
                     (bl[:, 2] - left.cx) / left.fx, (bl[:, 3] - left.cy) / left.fy,
                     (br[:, 0] - right.cx) / right.fx, (br[:, 2] - right.cx) / right.fx,
                     np.where(has_kp, (kp_u - left.cx) / left.fx, 0.0)], axis=1)
    n_geometric = used[:, :6].sum(1) + has_kp
    flag(valid & (n_geometric + (z_fixed is not None) < 3), "fewer than 3 usable measurements")
    valid = reason == ""

    # --- initial guess ------------------------------------------------------------------------
    local = _local_corners(hwl)
    if state_init is not None:
        state = _as_float(state_init, (n, 4), "state_init").copy()
        state = np.where(valid[:, None] & np.all(np.isfinite(state), 1, keepdims=True), state, 0.0)
        state[:, 2] = np.where(state[:, 2] > 0.5, state[:, 2], 10.0)
    else:
        baseline_norm = (left.offset[0] - right.offset[0])
        z_disp = left.fx * baseline_norm / np.maximum(disparity_px, 1e-3)
        # The box edges are corners nearer than the centre: push back by a quarter of the footprint.
        z_disp = z_disp + 0.25 * np.hypot(hwl[:, 1], hwl[:, 2])
        z_size = left.fy * hwl[:, 0] / np.maximum(bl[:, 3] - bl[:, 1], 1.0)
        z0 = z_disp if opt.use_right_box else z_size
        if z_init is not None:
            z0 = np.where(np.isfinite(z_init), _as_float(z_init, (n,), "z_init"), z0)
        if z_fixed is not None:
            z0 = z_fixed
        z0 = np.clip(np.where(np.isfinite(z0), z0, 10.0), 0.5, 500.0)
        u_c = (0.5 * (bl[:, 0] + bl[:, 2]) - left.cx) / left.fx
        x0 = u_c * (z0 + left.offset[2]) - left.offset[0]
        y0 = meas[:, 3] * (z0 + left.offset[2]) - left.offset[1]
        theta0 = wrap_angle(alpha + np.arctan2(x0, z0))
        state = np.stack([x0, y0, z0, theta0], axis=1)
    if z_fixed is not None:
        state[:, 2] = np.where(valid, z_fixed, state[:, 2])
    state0 = state.copy()

    # --- correspondences: keypoint or viewpoint -------------------------------------------------
    k = np.clip(kp_c, 0, 3)
    # The viewpoint residual where the geometry leaves theta unobservable: no keypoint (fewer than
    # two faces seen, or truncated), or no more measurements than unknowns.
    n_unknowns = 3 if z_fixed is not None else 4
    use_alpha = ~has_kp | (used[:, :6].sum(1) + has_kp <= n_unknowns)
    used[:, 6] = has_kp
    free = np.array([True, True, z_fixed is None, True])
    args = (local, meas, used, use_alpha, alpha, left, right, opt.alpha_weight)
    # Without a keypoint the viewpoint alone picks the corners, and near an edge-on face (two
    # corners within ``tie_px`` of the same edge) a small yaw error picks the wrong one: those
    # objects are solved again from yaws +-0.15 rad and the lowest cost is kept. Which objects
    # need it is known only after the solve, but the retries do not depend on it (they start from
    # the initial guess): every candidate's retries run in the main solve's batch (rows are
    # independent; one LM loop instead of two) and are used where the tie test asks for them.
    candidates = valid & ~has_kp
    spec = np.flatnonzero(candidates) if state_init is None else np.zeros(0, dtype=np.int64)
    # rows [n, n + c) start at +0.15 rad, rows [n + c, n + 2c) at -0.15 rad (c candidates)
    both = np.concatenate([spec, spec])
    start = state0[both].copy()
    start[:, 3] = wrap_angle(start[:, 3] + np.repeat([0.15, -0.15], spec.size))
    batch = np.concatenate([np.arange(n), both])
    out = _solve(np.concatenate([state, start]), np.concatenate([valid, np.ones(both.size, bool)]),
                 has_kp[batch], k[batch], free, _take_args(args, batch) if spec.size else args, opt)
    state, converged, total_iters, cost, corner_idx = (a[:n] for a in out)
    if spec.size:
        tie = _near_ties(state[spec], local[spec], left, right, opt.tie_px / left.fx)
        c = spec.size
        retry, at = spec[tie], np.flatnonzero(tie)
        st_r, conv_r, it_r, cost_r, idx_r = (np.concatenate([a[n + at], a[n + c + at]]) for a in out)
        r = retry.size
        pick = np.where(cost_r[r:] < cost_r[:r], np.arange(r, 2 * r), np.arange(r))
        total_iters[retry] += it_r[:r] + it_r[r:]
        better = cost_r[pick] < cost[retry] * (1 - 1e-9)
        rows, pick = retry[better], pick[better]
        state[rows], converged[rows], cost[rows], corner_idx[rows] = st_r[pick], conv_r[pick], cost_r[pick], idx_r[pick]

    res, _ = _residuals_and_jacobian(state, local, corner_idx, True, *args[1:])
    geo = np.concatenate([used, np.zeros((n, 1), bool)], axis=1)
    rms_px = np.sqrt(np.sum((res * left.fx) ** 2 * geo, 1) / np.maximum(geo.sum(1), 1))
    box = geo.copy()
    box[:, 6] = False
    box_rms_px = np.sqrt(np.sum((res * left.fx) ** 2 * box, 1) / np.maximum(box.sum(1), 1))
    finite = np.all(np.isfinite(state), axis=1) & (state[:, 2] > 0)
    status = np.where(valid, np.where(converged & finite, STATUS_OK, STATUS_NOT_CONVERGED), STATUS_INVALID)
    reason = np.where((status == STATUS_NOT_CONVERGED) & (reason == ""), "iteration limit or bad geometry", reason)
    state = np.where(valid[:, None], state, np.nan)
    location = state[:, :3]
    ry = wrap_angle(state[:, 3])
    corners = corners_from_boxes(np.nan_to_num(location), hwl, np.nan_to_num(ry))
    corners = np.where(valid[:, None, None], corners, np.nan)
    return BoxEstimate(location=location, rotation_y=ry, alpha=alpha_from_ry(ry, location[:, 0], location[:, 2]),
                       corners=corners, status=status.astype(str), reason=reason.astype(str), used=used,
                       use_alpha=use_alpha,
                       has_keypoint=has_kp, rms_px=np.where(valid, rms_px, np.nan), iterations=total_iters,
                       box_rms_px=np.where(valid, box_rms_px, np.nan))
