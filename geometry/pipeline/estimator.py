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
mask switches off dropped slots (:mod:`geometry.pipeline.box_solver`).

Both cameras are modelled with their full projection matrices: P2 = K [I | t2] is not a pure
intrinsic matrix in KITTI, so the normalised projection of a point X is
``(X + o) / (Z + o_z)`` with each camera's own offset ``o``
(:func:`geometry.pipeline.cameras.camera_offsets`).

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

from geometry.boxes3d import alpha_from_ry, corners_from_boxes, wrap_angle
from geometry.calib import RectifiedStereo
from geometry.pipeline.box_solver import (NUM_MEASUREMENTS, local_corners, near_ties, residuals_and_jacobian, solve,
                                          take_rows)
from geometry.pipeline.cameras import NormalisedCamera, camera_offsets
from geometry.shapes import check_shape

STATUS_OK = "ok"
STATUS_NOT_CONVERGED = "not_converged"
STATUS_INVALID = "invalid_input"
KEYPOINT_CONFLICT = "keypoint contradicts the boxes: solved without it"
KEYPOINT_GATED = "keypoint score below the gate: solved without it"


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
    used, disparity_px = _edges_and_disparity(bl, br, width, height, left, right, opt)
    if z_fixed is not None:
        z_fixed = _as_float(z_fixed, (n,), "z_fixed")
    reason = _invalid_reasons(bl, br, hwl, alpha, disparity_px, z_fixed, opt)
    valid = reason == ""

    def safe(arr: np.ndarray, fill) -> np.ndarray:
        """Harmless finite values in invalid rows, so that the batch can run on all rows."""
        return np.where(valid.reshape(-1, *([1] * (arr.ndim - 1))), arr, fill)

    bl = safe(bl, np.array([0.0, 0.0, 10.0, 10.0]))
    br = safe(br, np.array([0.0, 0.0, 9.0, 10.0]))
    hwl = safe(hwl, 1.0)
    alpha = safe(alpha, 0.0)
    disparity_px = safe(disparity_px, 1.0)
    used = safe(used, True)
    has_kp, meas = _measurements(bl, br, kp_u, kp_c, left, right, opt)
    n_geometric = used[:, :6].sum(1) + has_kp
    _flag(reason, valid & (n_geometric + (z_fixed is not None) < 3), "fewer than 3 usable measurements")
    valid = reason == ""

    local = local_corners(hwl)
    state0 = _initial_state(bl, hwl, alpha, disparity_px, meas, valid, left, right, opt,
                            z_init=z_init, z_fixed=z_fixed, state_init=state_init)
    # The viewpoint residual where the geometry leaves theta unobservable: no keypoint (fewer than
    # two faces seen, or truncated), or no more measurements than unknowns.
    n_unknowns = 3 if z_fixed is not None else 4
    use_alpha = ~has_kp | (used[:, :6].sum(1) + has_kp <= n_unknowns)
    used[:, 6] = has_kp
    free = np.array([True, True, z_fixed is None, True])
    args = (local, meas, used, use_alpha, alpha, left, right, opt.alpha_weight)
    retry_rows = np.flatnonzero(valid & ~has_kp) if state_init is None else np.zeros(0, dtype=np.int64)
    state, converged, total_iters, corner_idx = _solve_with_tie_retries(
        state0, valid, has_kp, np.clip(kp_c, 0, 3), free, args, retry_rows, opt)

    res, _ = residuals_and_jacobian(state, local, corner_idx, True, *args[1:])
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


def _flag(reason: np.ndarray, mask: np.ndarray, why: str) -> None:
    """Give the rows ``mask`` the reason ``why``, where they have none yet (the first reason wins)."""
    reason[mask & (reason == "")] = why


def _edges_and_disparity(bl: np.ndarray, br: np.ndarray, width: float, height: float, left: NormalisedCamera,
                         right: NormalisedCamera, opt: EstimatorOptions) -> tuple[np.ndarray, np.ndarray]:
    """(N, 7) bool, the box slots 0-5 that are measurements (edges near the border of the
    ``width`` x ``height`` images are not; slot 6 is set later), and (N,) the box disparity in
    pixels, from an edge seen in both images."""
    mu, mv = opt.truncation_margin_u_px, opt.truncation_margin_v_px
    used = np.ones((bl.shape[0], NUM_MEASUREMENTS), dtype=bool)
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
    return used, np.where(pair_ok.any(1), d_edges, d_centre) - (left.cx - right.cx)


def _invalid_reasons(bl: np.ndarray, br: np.ndarray, hwl: np.ndarray, alpha: np.ndarray, disparity_px: np.ndarray,
                     z_fixed: np.ndarray | None, opt: EstimatorOptions) -> np.ndarray:
    """(N,) object array: why each row cannot be solved, "" for the valid ones."""
    reason = np.full(bl.shape[0], "", dtype=object)
    _flag(reason, ~np.all(np.isfinite(bl), 1) | ~np.all(np.isfinite(br), 1), "non-finite box")
    _flag(reason, ~np.all(np.isfinite(hwl), 1) | ~np.isfinite(alpha), "non-finite dimensions or alpha")
    _flag(reason, (bl[:, 2] <= bl[:, 0]) | (bl[:, 3] <= bl[:, 1]), "empty left box")
    _flag(reason, (br[:, 2] <= br[:, 0]) | (br[:, 3] <= br[:, 1]), "empty right box")
    _flag(reason, np.any(hwl <= 0, axis=1), "non-positive dimensions")
    if opt.use_right_box:
        _flag(reason, ~(disparity_px > 0), "non-positive box disparity")
    if z_fixed is not None:
        _flag(reason, ~(z_fixed > 0), "non-positive fixed depth")
    return reason


def _measurements(bl: np.ndarray, br: np.ndarray, kp_u: np.ndarray, kp_c: np.ndarray, left: NormalisedCamera,
                  right: NormalisedCamera, opt: EstimatorOptions) -> tuple[np.ndarray, np.ndarray]:
    """(N,) bool, the keypoint is one (the "none" rule), and the (N, 7) normalised measurements."""
    has_kp = (kp_c >= 0) & (kp_c <= 3) & np.isfinite(kp_u)
    has_kp &= (kp_u > bl[:, 0] + opt.keypoint_edge_margin_px) & (kp_u < bl[:, 2] - opt.keypoint_edge_margin_px)
    meas = np.stack([(bl[:, 0] - left.cx) / left.fx, (bl[:, 1] - left.cy) / left.fy,
                     (bl[:, 2] - left.cx) / left.fx, (bl[:, 3] - left.cy) / left.fy,
                     (br[:, 0] - right.cx) / right.fx, (br[:, 2] - right.cx) / right.fx,
                     np.where(has_kp, (kp_u - left.cx) / left.fx, 0.0)], axis=1)
    return has_kp, meas


def _initial_state(bl: np.ndarray, hwl: np.ndarray, alpha: np.ndarray, disparity_px: np.ndarray, meas: np.ndarray,
                   valid: np.ndarray, left: NormalisedCamera, right: NormalisedCamera, opt: EstimatorOptions, *,
                   z_init: np.ndarray | None, z_fixed: np.ndarray | None, state_init: np.ndarray | None
                   ) -> np.ndarray:
    """(N, 4) start of the solve: ``state_init``, else depth from the disparity (or the box height
    without the right box) and x, y, theta from the left box and the viewpoint."""
    n = bl.shape[0]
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
    return state


def _solve_with_tie_retries(state0: np.ndarray, valid: np.ndarray, has_kp: np.ndarray, k: np.ndarray,
                            free: np.ndarray, args: tuple, spec: np.ndarray, opt: EstimatorOptions
                            ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Solve every row from ``state0``; the rows ``spec`` (valid, no keypoint) also from yaws +-0.15 rad,
    kept where the solved box is near an edge-on face and a retry costs less.

    Without a keypoint the viewpoint alone picks the corners, and near an edge-on face (two
    corners within ``tie_px`` of the same edge) a small yaw error picks the wrong one: those
    objects are solved again from yaws +-0.15 rad and the lowest cost is kept. Which objects
    need it is known only after the solve, but the retries do not depend on it (they start from
    the initial guess): every candidate's retries run in the main solve's batch (rows are
    independent; one LM loop instead of two) and are used where the tie test asks for them.
    Returns state (N, 4), converged (N,), iterations (N,) and the corners of the slots (N, 7).
    """
    n = state0.shape[0]
    local, left, right = args[0], args[5], args[6]
    # rows [n, n + c) start at +0.15 rad, rows [n + c, n + 2c) at -0.15 rad (c candidates)
    both = np.concatenate([spec, spec])
    start = state0[both].copy()
    start[:, 3] = wrap_angle(start[:, 3] + np.repeat([0.15, -0.15], spec.size))
    batch = np.concatenate([np.arange(n), both])
    out = solve(np.concatenate([state0, start]), np.concatenate([valid, np.ones(both.size, bool)]),
                has_kp[batch], k[batch], free, take_rows(args, batch) if spec.size else args, opt)
    state, converged, total_iters, cost, corner_idx = (a[:n] for a in out)
    if spec.size:
        tie = near_ties(state[spec], local[spec], left, right, opt.tie_px / left.fx)
        c = spec.size
        retry, at = spec[tie], np.flatnonzero(tie)
        st_r, conv_r, it_r, cost_r, idx_r = (np.concatenate([a[n + at], a[n + c + at]]) for a in out)
        r = retry.size
        pick = np.where(cost_r[r:] < cost_r[:r], np.arange(r, 2 * r), np.arange(r))
        total_iters[retry] += it_r[:r] + it_r[r:]
        better = cost_r[pick] < cost[retry] * (1 - 1e-9)
        rows, pick = retry[better], pick[better]
        state[rows], converged[rows], cost[rows], corner_idx[rows] = st_r[pick], conv_r[pick], cost_r[pick], idx_r[pick]
    return state, converged, total_iters, corner_idx
