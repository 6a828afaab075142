"""The 3D part of the pipeline after the network: estimator -> dense alignment -> rectify.

Shared by ``model.predict`` and the service (docs/CONTRACTS.md). Input detections must already be
in the pixels of the images passed here (``Detections.rescaled`` then ``Detections.clipped``).

Stages, per object (all batched over the N detections):

0. With a model's box silhouette, the detected (label-style) boxes become the projected 3D boxes
   the estimator models (:mod:`geometry.pipeline.silhouette`).
1. :func:`geometry.pipeline.estimator.estimate_boxes` from the stereo boxes, keypoint (gated by its score),
   dimensions and viewpoint: the coarse box (``depth_coarse``). An object whose coarse box did not
   converge or is outside the :mod:`geometry.pipeline.plausibility` bounds is solved once more without its
   keypoint, starting from the depth its box height gives with its dimensions (``retried``); the
   retry is kept where it converges inside the bounds.
2. :func:`geometry.pipeline.alignment.align_boxes`: the depth that best explains the images (objects with
   a converged coarse box only).
3. Rectify: x and y are first scaled along the left camera's ray to the aligned depth (the box keeps
   its projection), then the estimator re-solves x, y, theta with z fixed. Where that solve fails,
   the scaled box is kept.
3b. Width and length (:mod:`geometry.pipeline.dimension_fit`): for aligned objects with a perspective
   keypoint, the image extents of the aligned box give width and length (a prior keeps them near
   the network's values); stages 1-3 then run again with them, the alignment starting from the
   first one's depth (the visible corner kept in place) and searching only around it. A keypoint
   that stage 1 dropped as contradicting the boxes takes part, and the second solve checks it
   with a looser threshold (``DimensionFitOptions.keypoint_conflict_px``: the contradiction was
   measured against the network's dimensions, which the fit replaced); of the two opposite yaws
   that give the same box, a row that keeps such a keypoint takes the one nearer the network's
   viewpoint (its keypoint's corner is in doubt). Rows whose second solve fails keep the first
   result. ``dimension_fit=DimensionFitOptions(enabled=False)`` skips this stage.
4. The final box is checked against the bounds again: outside them its status is "implausible".

Only objects with status "ok" are reported (``Objects3D.valid``); records and KITTI lines leave
the others out, and ``geometry.kitti.records.dropped_records`` says why. An object with too few valid
pixels keeps its coarse box (``aligned`` False, ``align_status == "too_few_pixels"``).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, fields, replace

import numpy as np

from geometry.pipeline.alignment import AlignmentOptions, align_boxes
from geometry.boxes3d import alpha_from_ry, corners_from_boxes, wrap_angle
from geometry.calib import RectifiedStereo
from geometry.detections import Detections
from geometry.pipeline.dimension_fit import DimensionFitOptions, fit_dimensions
from geometry.errors import ShapeError
from geometry.pipeline.cameras import camera_offsets
from geometry.pipeline.estimator import (KEYPOINT_CONFLICT, STATUS_INVALID, STATUS_NOT_CONVERGED, STATUS_OK,
                                         EstimatorOptions, estimate_boxes)
from geometry.pipeline.plausibility import PlausibilityBounds, implausible_reasons
from geometry.pipeline.silhouette import to_projected_boxes

STATUS_IMPLAUSIBLE = "implausible"
EDGE_NAMES = ("x1", "y1", "x2", "y2", "right x1", "right x2")  # slots 0-5 of the estimator
ALIGN_DISABLED = "disabled"
ALIGN_SKIPPED = "skipped"  # the estimator gave no box to align
# coarse depth candidates of the second alignment (stage 3b), around the first one's result
REFIT_COARSE_COUNT = 5


@dataclass(frozen=True)
class Objects3D:
    """3D boxes of N detections (row i belongs to detection i), float64.

    location: (N, 3) bottom centre in ``rect`` metres (KITTI location); dimensions: (N, 3) h w l;
    rotation_y, alpha: (N,) radians (alpha from the final pose); corners: (N, 8, 3) ``rect``,
    :mod:`geometry.boxes3d` order; depth_coarse: (N,) the estimator's z before alignment;
    aligned: (N,) bool; status: (N,) str, the status of the final box ("ok", "not_converged",
    "invalid_input", "implausible"); reason: (N,) str, why (also set for some "ok" boxes, e.g. a
    dropped keypoint); align_status: (N,) str ("aligned", "too_few_pixels", "disabled",
    "skipped"); edges_used: (N, 6) bool, the box edges (``EDGE_NAMES``) that were measurements
    (False: truncated); keypoint_used: (N,) bool; retried: (N,) bool, solved again without the
    keypoint; dimensions_fitted: (N,) bool, width and length from the image extents (stage 3b);
    align_cost: (N,) mean SSD per pixel at the aligned depth (NaN where not aligned); align_pixels:
    (N,) int, the pixels it used; score_3d: (N,) optional confidence of the 3D box (:mod:`geometry.pipeline.confidence`: set after the
    pipeline for a model that carries a confidence model, else None); depth_interval: (N, 2) optional
    90 % interval [lo, hi] metres of the depth z (:mod:`geometry.pipeline.depth_interval`; NaN where
    not aligned);
    timing_ms: {"estimate": ms, "align": ms (alignment and rectify)}.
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
    reason: np.ndarray | None = None
    edges_used: np.ndarray | None = None
    keypoint_used: np.ndarray | None = None
    retried: np.ndarray | None = None
    dimensions_fitted: np.ndarray | None = None
    align_cost: np.ndarray | None = None
    align_pixels: np.ndarray | None = None
    score_3d: np.ndarray | None = None
    depth_interval: np.ndarray | None = None
    timing_ms: dict = field(default_factory=dict)

    def __len__(self) -> int:
        return int(self.location.shape[0])

    @property
    def valid(self) -> np.ndarray:
        """(N,) bool: the rows that are reported: status "ok" and a finite location and yaw."""
        finite = np.all(np.isfinite(self.location), axis=1) & np.isfinite(self.rotation_y)
        return (self.status == STATUS_OK) & finite

    def take(self, rows: np.ndarray) -> "Objects3D":
        """The rows ``rows`` (an index array or a boolean mask) of every per-object field."""
        return replace(self, **{f.name: getattr(self, f.name)[rows] for f in fields(self)
                                if isinstance(getattr(self, f.name), np.ndarray)})


def scale_along_ray(location: np.ndarray, z_new: np.ndarray, stereo: RectifiedStereo) -> np.ndarray:
    """Move (N, 3) points along the left camera's rays to depths (N,): the projection is kept."""
    left, _ = camera_offsets(stereo)
    loc = np.asarray(location, dtype=np.float64)
    scale = (np.asarray(z_new) + left.offset[2]) / (loc[:, 2] + left.offset[2])
    out = (loc + left.offset) * scale[:, None] - left.offset
    out[:, 2] = z_new
    return out


def geometry_boxes(dets: Detections, silhouette: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
    """(N, 4) left and right projected 3D boxes, the boxes the estimator models: a row's own
    ``projected_boxes_*`` where the model gives them (finite), else its label-style boxes widened
    by the class's ``silhouette`` (C, 4) (unchanged for None or zeros)."""
    left, right = dets.boxes_left, dets.boxes_right
    if silhouette is not None and np.any(np.asarray(silhouette) != 0):
        left = to_projected_boxes(left, dets.labels, silhouette)
        right = to_projected_boxes(right, dets.labels, silhouette)
    own = (np.all(np.isfinite(dets.projected_boxes_left), axis=1)
           & np.all(np.isfinite(dets.projected_boxes_right), axis=1))[:, None]
    return np.where(own, dets.projected_boxes_left, left), np.where(own, dets.projected_boxes_right, right)


def estimate_objects(dets: Detections, stereo: RectifiedStereo, left_rgb: np.ndarray | None,
                     right_rgb: np.ndarray | None, *, align: bool = True,
                     image_size: tuple[int, int] | None = None,
                     estimator_options: EstimatorOptions = EstimatorOptions(),
                     alignment_options: AlignmentOptions = AlignmentOptions(),
                     dimension_priors: np.ndarray | None = None,
                     bounds: PlausibilityBounds = PlausibilityBounds(),
                     z_init_m: np.ndarray | None = None, z_start_m: np.ndarray | None = None,
                     silhouette: np.ndarray | None = None,
                     dimension_fit: DimensionFitOptions = DimensionFitOptions()) -> Objects3D:
    """3D boxes for the detections ``dets`` of one stereo pair.

    left_rgb, right_rgb: (H, W, 3) uint8 RGB (may be None when ``align`` is False and
    ``image_size`` is given). image_size: (W, H), default the images' size.
    dimension_priors: (C, 3) h w l metres per class (label 1 is row 0), for the dimension bound;
    None skips that bound. bounds: the :mod:`geometry.pipeline.plausibility` bounds.
    z_init_m: (N,) optional initial depth of the estimator; z_start_m: (N,) optional start depth of
    the alignment (default: the coarse depth). Both exist for the oracle check.
    silhouette: (C, 4) the model's box silhouette (:mod:`geometry.pipeline.silhouette`): the detections'
    label-style boxes are first mapped to the projected 3D boxes the estimator models, except
    where the detections carry their own ``projected_boxes_*`` (:func:`geometry_boxes`). None (or
    zeros): the boxes are taken as projected boxes (e.g. ground-truth projections).
    dimension_fit: the width/length refinement of stage 3b (``enabled=False`` keeps the
    detections' dimensions, e.g. ground-truth ones).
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
    if n:
        dets = replace(dets, **dict(zip(("boxes_left", "boxes_right"), geometry_boxes(dets, silhouette))))
    kw = dict(align=align, image_size=image_size, estimator_options=estimator_options,
              alignment_options=alignment_options, dimension_priors=dimension_priors, bounds=bounds)
    objs = _estimate_and_align(dets, dets.dimensions.astype(np.float64), stereo, left_rgb, right_rgb,
                               z_init_m=z_init_m, z_start_m=z_start_m, **kw)
    if not (align and dimension_fit.enabled and n):
        return objs
    # --- 3b: width and length from the aligned box's image extents, then solve those again -----
    t0 = time.perf_counter()
    # a keypoint the estimator dropped as contradicting the boxes takes part: wrong dimensions
    # are a cause of that contradiction
    conflict = objs.reason == KEYPOINT_CONFLICT
    with_keypoint = objs.keypoint_used | conflict
    rows = np.flatnonzero(objs.valid & objs.aligned & with_keypoint)
    if rows.size == 0:
        return objs
    d = dets[rows]
    corner = objs.corners[rows, np.clip(d.keypoint_corner, 0, 3)]
    fit = fit_dimensions(d.boxes_left, d.boxes_right, d.keypoint_u, d.keypoint_corner, objs.edges_used[rows],
                         corner[:, [0, 2]], objs.rotation_y[rows], objs.dimensions[rows], stereo, dimension_fit)
    rows, hwl = rows[fit.fitted], fit.dimensions[fit.fitted]
    if rows.size == 0:
        return objs
    # the alignment starts where the first one ended, with the centre moved so that the visible
    # corner stays put (the new dimensions change the centre's offset from it), and searches
    # only the neighbourhood of that depth
    moved = corners_from_boxes(objs.location[rows], hwl, objs.rotation_y[rows])
    moved_corner = moved[np.arange(rows.size), d.keypoint_corner[fit.fitted]]
    z_start = objs.location[rows, 2] + corner[fit.fitted, 2] - moved_corner[:, 2]
    near = replace(alignment_options, coarse_count=min(alignment_options.coarse_count, REFIT_COARSE_COUNT))
    kw["alignment_options"] = near
    # the dimensions now fit the keypoint: the conflict check (made against the network's
    # dimensions) is repeated with a looser threshold (docs/GEOMETRY.md section 1c)
    kw["estimator_options"] = replace(estimator_options, keypoint_conflict_px=dimension_fit.keypoint_conflict_px)
    again = _estimate_and_align(dets[rows], hwl, stereo, left_rgb, right_rgb,
                                z_init_m=None if z_init_m is None else np.asarray(z_init_m, np.float64)[rows],
                                z_start_m=z_start, **kw)
    t1 = time.perf_counter()
    keep = rows[again.valid]
    merged = _replace_rows(objs, keep, again.take(again.valid))
    merged = _face_viewpoint(merged, keep[conflict[keep] & again.keypoint_used[again.valid]], dets.alpha)
    # the fit's own time counts as estimation; depth_coarse stays that of the detections' own
    # dimensions (what the alignment improved on)
    fit_ms = 1e3 * (t1 - t0) - again.timing_ms["estimate"] - again.timing_ms["align"]
    timing = {"estimate": objs.timing_ms["estimate"] + again.timing_ms["estimate"] + fit_ms,
              "align": objs.timing_ms["align"] + again.timing_ms["align"]}
    fitted = np.zeros(n, dtype=bool)
    fitted[keep] = True
    return replace(merged, depth_coarse=objs.depth_coarse, dimensions_fitted=fitted, timing_ms=timing)


def _face_viewpoint(objs: Objects3D, rows: np.ndarray, alpha: np.ndarray) -> Objects3D:
    """``objs`` with the boxes of ``rows`` turned by pi where that brings their alpha nearer to
    ``alpha`` (N,): the same box in space, facing the other way."""
    flip = np.zeros(len(objs), dtype=bool)
    flip[rows] = np.abs(wrap_angle(objs.alpha[rows] - alpha[rows])) > np.pi / 2
    if not flip.any():
        return objs
    ry = np.where(flip, wrap_angle(objs.rotation_y + np.pi), objs.rotation_y)
    corners = objs.corners.copy()
    corners[flip] = corners_from_boxes(objs.location[flip], objs.dimensions[flip], ry[flip])
    return replace(objs, rotation_y=ry, alpha=np.where(flip, wrap_angle(objs.alpha + np.pi), objs.alpha),
                   corners=corners)


def _replace_rows(objs: Objects3D, rows: np.ndarray, new: Objects3D) -> Objects3D:
    """``objs`` with rows ``rows`` taken from ``new`` (``len(new) == len(rows)``)."""
    changes = {}
    for f in fields(objs):
        value = getattr(objs, f.name)
        if isinstance(value, np.ndarray):
            strings = value.dtype.kind == "U"  # a fixed-width str array would cut longer notes
            value = value.astype(object) if strings else value.copy()
            value[rows] = getattr(new, f.name)
            changes[f.name] = value.astype(str) if strings else value
    return replace(objs, **changes)


def _estimate_and_align(dets: Detections, hwl: np.ndarray, stereo: RectifiedStereo, left_rgb: np.ndarray | None,
                        right_rgb: np.ndarray | None, *, align: bool, image_size: tuple[int, int],
                        estimator_options: EstimatorOptions, alignment_options: AlignmentOptions,
                        dimension_priors: np.ndarray | None, bounds: PlausibilityBounds,
                        z_init_m: np.ndarray | None, z_start_m: np.ndarray | None) -> Objects3D:
    """Stages 1-4 for detections with projected boxes and the dimensions ``hwl`` (N, 3)."""
    n = len(dets)

    def implausible(location: np.ndarray, rows: np.ndarray | slice = slice(None)) -> np.ndarray:
        return implausible_reasons(location, hwl[rows], dets.labels[rows], stereo, image_size,
                                   dimension_priors, bounds)

    t0 = time.perf_counter()
    est = estimate_boxes(dets.boxes_left, dets.boxes_right, dets.keypoint_u, dets.keypoint_corner, hwl,
                         dets.alpha, stereo, image_size, z_init=z_init_m, keypoint_score=dets.keypoint_score,
                         options=estimator_options)
    location = est.location.copy()
    ry = est.rotation_y.copy()
    status = est.status.astype(object)
    reason = est.reason.astype(object)
    keypoint_used = est.has_keypoint.copy()
    edges_used = est.used[:, :6].copy()
    depth_coarse = est.location[:, 2].copy()
    retried = np.zeros(n, dtype=bool)
    # --- retry: no keypoint, from the depth of the box height --------------------------------
    bad = (status == STATUS_NOT_CONVERGED) | ((status == STATUS_OK) & (implausible(location) != ""))
    if bad.any():
        rows = np.flatnonzero(bad)
        d = dets[rows]
        height_px = d.boxes_left[:, 3] - d.boxes_left[:, 1]
        z_size = np.where(edges_used[rows, 1] & edges_used[rows, 3] & (height_px > 1),
                          stereo.fy * hwl[rows, 0] / np.maximum(height_px, 1.0), np.nan)
        again = estimate_boxes(d.boxes_left, d.boxes_right, d.keypoint_u, np.full(rows.size, -1), hwl[rows],
                               d.alpha, stereo, image_size, z_init=z_size, options=estimator_options)
        good = (again.status == STATUS_OK) & (implausible(again.location, rows) == "")
        take = rows[good]
        retried[rows] = True
        location[take], ry[take] = again.location[good], again.rotation_y[good]
        status[take], reason[take] = STATUS_OK, "solved again without the keypoint"
        keypoint_used[take] = False
        depth_coarse[take] = again.location[good, 2]
    t1 = time.perf_counter()
    aligned = np.zeros(n, dtype=bool)
    align_cost = np.full(n, np.nan)
    align_pixels = np.zeros(n, dtype=np.int64)
    align_status = np.full(n, ALIGN_DISABLED if not align else ALIGN_SKIPPED, dtype=object)
    valid = status != STATUS_INVALID
    solved = status == STATUS_OK
    if align and solved.any():
        sel = np.flatnonzero(solved)
        start = None if z_start_m is None else np.asarray(z_start_m, dtype=np.float64)[sel]
        # errstate: the parabola refinement subtracts the infinite costs of depth candidates
        # with too few pixels before it masks them out (harmless: those give no offset)
        with np.errstate(invalid="ignore"):
            res = align_boxes(left_rgb, right_rgb, stereo, location[sel], hwl[sel], ry[sel],
                              dets.boxes_left[sel], dets.boundary_u[sel], z_start_m=start,
                              options=alignment_options)
        align_status[sel] = res.status
        align_cost[sel] = np.where(res.aligned, res.cost, np.nan)
        align_pixels[sel] = res.n_pixels
        done = sel[res.aligned]
        aligned[done] = True
        if done.size:
            z_al = res.depth_m[res.aligned]
            scaled = scale_along_ray(location[done], z_al, stereo)
            state0 = np.concatenate([scaled, ry[done, None]], axis=1)
            d = dets[done]
            # the rectify step uses the keypoint only where the coarse solve kept it
            kc = np.where(keypoint_used[done], d.keypoint_corner, -1)
            rect = estimate_boxes(d.boxes_left, d.boxes_right, d.keypoint_u, kc, hwl[done],
                                  d.alpha, stereo, image_size, z_fixed=z_al, state_init=state0,
                                  options=estimator_options)
            good = rect.status == STATUS_OK
            location[done] = np.where(good[:, None], rect.location, scaled)
            ry[done] = np.where(good, rect.rotation_y, ry[done])
    # --- what is reported must lie inside the bounds -----------------------------------------
    why = implausible(location)
    out = (status == STATUS_OK) & (why != "")
    status[out], reason[out] = STATUS_IMPLAUSIBLE, why[out]
    t2 = time.perf_counter()
    corners = corners_from_boxes(np.nan_to_num(location), hwl, np.nan_to_num(ry))
    corners = np.where(valid[:, None, None], corners, np.nan)
    return Objects3D(location=location, dimensions=hwl, rotation_y=ry,
                     alpha=alpha_from_ry(ry, location[:, 0], location[:, 2]), corners=corners,
                     depth_coarse=depth_coarse, aligned=aligned, status=status.astype(str),
                     align_status=align_status.astype(str), reason=reason.astype(str), edges_used=edges_used,
                     keypoint_used=keypoint_used, retried=retried, dimensions_fitted=np.zeros(n, dtype=bool),
                     align_cost=align_cost, align_pixels=align_pixels,
                     timing_ms={"estimate": 1e3 * (t1 - t0), "align": 1e3 * (t2 - t1)})
