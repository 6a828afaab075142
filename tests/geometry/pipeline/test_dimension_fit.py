"""Width and length from the image extents (geometry/pipeline/dimension_fit.py, pipeline stage 3b)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from geometry.boxes3d import alpha_from_ry, corners_from_boxes, wrap_angle
from geometry.calib import KITTI_P2, KITTI_P3, RectifiedStereo
from geometry.detections import Detections
from geometry.pipeline.dimension_fit import DimensionFitOptions, fit_dimensions
from geometry.pipeline.estimator import KEYPOINT_CONFLICT
from geometry.iou3d import iou3d_pairs
from geometry.eval.oracle import oracle_measurements
from geometry.pipeline.objects3d import estimate_objects
from geometry.kitti.records import object_records
from geometry.synth.render import render_scene
from geometry.synth.scenes import Scene
from geometry.synth.settings import SynthSettings

STEREO = RectifiedStereo(KITTI_P2, KITTI_P3)
MEAN_HWL = np.array([1.53, 1.63, 3.88])  # KITTI's mean car: what a network that learnt no size says
# the oracle's edges carry 0.5 px of noise at every box size: no discount for large boxes
EXACT_EDGES = DimensionFitOptions(edge_noise_reference_px=None)


def _measurements(loc, hwl, ry):
    """Exact projected boxes, the keypoint (nearest bottom corner) and its corner's rect x, z."""
    c = corners_from_boxes(loc, hwl, ry)
    uv_l, uv_r = STEREO.project_left(c), STEREO.project_right(c)
    boxes_l = np.concatenate([uv_l.min(1), uv_l.max(1)], 1)
    boxes_r = np.concatenate([uv_r.min(1), uv_r.max(1)], 1)
    k = np.argmin(np.linalg.norm(c[:, :4, [0, 2]], axis=2), axis=1)
    rows = np.arange(len(loc))
    return boxes_l, boxes_r, uv_l[rows, k, 0], k, c[rows, k][:, [0, 2]]


def test_exact_extents_give_the_true_width_and_length() -> None:
    loc = np.array([[-3.0, 1.6, 10.0], [4.0, 1.7, 18.0], [1.0, 1.6, 28.0]])
    hwl = np.array([[1.5, 1.75, 4.6], [1.45, 1.52, 3.3], [1.55, 1.70, 4.3]])
    ry = np.array([0.6, -2.2, 1.1])
    bl, br, ku, k, xz = _measurements(loc, hwl, ry)
    start = np.tile(MEAN_HWL, (3, 1))
    used = np.ones((3, 6), dtype=bool)
    fit = fit_dimensions(bl, br, ku, k, used, xz, ry + 0.1, start, STEREO, DimensionFitOptions(prior_px=0.01))
    assert fit.fitted.all()
    np.testing.assert_allclose(fit.dimensions[:, 1:], hwl[:, 1:], atol=0.01)
    np.testing.assert_array_equal(fit.dimensions[:, 0], start[:, 0])  # height is not the fit's
    # the default prior (tuned for a network's noisy edges) moves part of the way: more where the
    # faces are large in the image (measured: 54 %, 36 %, 7 % of the length error at 10, 18, 28 m,
    # with every box's edges weighed alike; the default's discount of large boxes: the next test)
    fit = fit_dimensions(bl, br, ku, k, used, xz, ry, start, STEREO, EXACT_EDGES)
    moved = 1.0 - np.abs(fit.dimensions[:, 2] - hwl[:, 2]) / np.abs(start[:, 2] - hwl[:, 2])
    assert np.all(moved > 0.03) and moved[0] > 0.4 and moved[0] > moved[1] > moved[2], moved


def test_large_boxes_lean_more_on_the_prior_and_small_ones_are_unchanged() -> None:
    """edge_noise_reference_px: the edges of a box taller than the reference count
    sqrt(reference / height) as much (a box's edge error grows with its size); smaller boxes fit
    exactly as without it."""
    loc = np.array([[-3.0, 1.6, 7.0], [2.0, 1.6, 12.0], [1.0, 1.6, 30.0]])
    hwl = np.array([[1.5, 1.75, 4.6], [1.45, 1.52, 3.3], [1.55, 1.70, 4.3]])
    ry = np.array([0.6, -2.2, 1.1])
    bl, br, ku, k, xz = _measurements(loc, hwl, ry)
    height = bl[:, 3] - bl[:, 1]
    assert height[0] > 120 and height[2] < 60, height
    start = np.tile(MEAN_HWL, (3, 1))
    used = np.ones((3, 6), dtype=bool)
    plain = fit_dimensions(bl, br, ku, k, used, xz, ry, start, STEREO, EXACT_EDGES)
    scaled = fit_dimensions(bl, br, ku, k, used, xz, ry, start, STEREO,
                            DimensionFitOptions(edge_noise_reference_px=60.0))
    moved = {name: np.abs(fit.dimensions[:, 2] - start[:, 2]) for name, fit in (("plain", plain), ("scaled", scaled))}
    assert moved["scaled"][0] < 0.9 * moved["plain"][0], moved  # the near car keeps more of the prior
    assert moved["scaled"][1] < moved["plain"][1], moved
    np.testing.assert_allclose(scaled.dimensions[2], plain.dimensions[2], atol=1e-9)  # under the reference


def test_rows_without_a_keypoint_or_with_unmeasured_faces_keep_their_dimensions() -> None:
    loc = np.array([[-3.0, 1.6, 12.0], [2.0, 1.6, 15.0]])
    hwl = np.array([[1.5, 1.7, 4.5], [1.5, 1.7, 4.5]])
    ry = np.array([0.7, 0.9])
    bl, br, ku, k, xz = _measurements(loc, hwl, ry)
    start = np.tile(MEAN_HWL, (2, 1))
    k = np.array([-1, k[1]])  # no keypoint on row 0
    used = np.ones((2, 6), dtype=bool)
    used[1, [0, 2, 4, 5]] = False  # every u edge of row 1 truncated: only the prior is left
    fit = fit_dimensions(bl, br, ku, k, used, xz, ry, start, STEREO)
    assert not fit.fitted[0] and fit.fitted[1]
    np.testing.assert_allclose(fit.dimensions, start, atol=1e-6)
    off = fit_dimensions(bl, br, ku, k, np.ones((2, 6), bool), xz, ry, start, STEREO, DimensionFitOptions(enabled=False))
    assert not off.fitted.any()
    np.testing.assert_array_equal(off.dimensions, start)


def test_the_change_is_bounded_by_max_sigma() -> None:
    loc = np.array([[-2.0, 1.6, 9.0]])
    hwl = np.array([[1.5, 1.7, 6.5]])  # far longer than any car the start allows
    ry = np.array([0.5])
    bl, br, ku, k, xz = _measurements(loc, hwl, ry)
    opts = DimensionFitOptions(prior_px=0.01, max_sigma=2.0)
    fit = fit_dimensions(bl, br, ku, k, np.ones((1, 6), bool), xz, ry, MEAN_HWL[None], STEREO, opts)
    assert fit.dimensions[0, 2] == pytest.approx(MEAN_HWL[2] * np.exp(2.0 * opts.relative_std_wl[1]), rel=1e-6)


@pytest.fixture(scope="module")
def car_frame():
    """Car-shaped bodies (recessed faces, wheels) whose sizes are far from the mean car."""
    loc = np.array([[-4.0, 1.65, 9.5], [3.0, 1.7, 14.0], [-2.5, 1.6, 21.0], [5.0, 1.6, 26.0]])
    hwl = np.array([[1.5, 1.78, 4.6], [1.45, 1.50, 3.3], [1.55, 1.75, 4.5], [1.5, 1.55, 3.4]])
    ry = np.array([0.5, -2.3, 2.2, -0.8])
    return render_scene(Scene.from_boxes(loc, hwl, ry, seed=3), SynthSettings())


def test_pipeline_recovers_length_from_the_images(car_frame) -> None:
    """Measurements of a perfect network except the size (the class mean): stage 3b must bring
    length and 3D IoU close to the truth; without it the boxes keep the mean car's length."""
    size = (car_frame.left.shape[1], car_frame.left.shape[0])
    dets, truth = oracle_measurements(car_frame.labels, car_frame.stereo, size, np.random.default_rng(0), 0.5)
    assert len(dets) >= 3
    dets = replace(dets, dimensions=np.tile(MEAN_HWL, (len(dets), 1)).astype(np.float32))
    true_box = np.concatenate([truth["location"], truth["dimensions"], truth["rotation_y"][:, None]], 1)
    out = {}
    # near-exact edges (0.5 px): weighed alike at every box size, as their noise is
    for name, opts in (("fit", EXACT_EDGES), ("off", DimensionFitOptions(enabled=False))):
        objs = estimate_objects(dets, car_frame.stereo, car_frame.left, car_frame.right, dimension_fit=opts)
        assert objs.valid.all()
        assert objs.dimensions_fitted.any() == (name == "fit")
        notes = [r["estimate"]["dimensions_fitted"] for r in object_records(dets, objs, ("Car",))]
        assert notes == objs.dimensions_fitted.tolist()
        box = np.concatenate([objs.location, objs.dimensions, objs.rotation_y[:, None]], 1)
        out[name] = (np.abs(objs.dimensions[:, 2] - truth["dimensions"][:, 2]), iou3d_pairs(box, true_box))
    dl_fit, iou_fit = out["fit"]
    dl_off, iou_off = out["off"]
    assert np.median(dl_off) > 0.5
    assert np.median(dl_fit) < 0.5 * np.median(dl_off), (dl_fit, dl_off)
    assert iou_fit.mean() > iou_off.mean() + 0.05, (iou_fit, iou_off)


def test_a_keypoint_that_contradicted_wrong_dimensions_is_used_after_the_refit(car_frame) -> None:
    """Dimensions 15 % too wide and 35 % too long: stage 1 drops the nearest car's (right) keypoint
    as contradicting the boxes. After the refit the second solve keeps it, and the box is better
    than the one solved without it."""
    size = (car_frame.left.shape[1], car_frame.left.shape[0])
    dets, truth = oracle_measurements(car_frame.labels, car_frame.stereo, size, np.random.default_rng(0), 0.5)
    dets = replace(dets, dimensions=(truth["dimensions"] * [1.0, 1.15, 1.35]).astype(np.float32),
                   alpha=(truth["alpha"] + 0.3).astype(np.float32))
    true_box = np.concatenate([truth["location"], truth["dimensions"], truth["rotation_y"][:, None]], 1)
    first = estimate_objects(dets, car_frame.stereo, car_frame.left, car_frame.right,
                             dimension_fit=DimensionFitOptions(enabled=False))
    conflict = first.reason == KEYPOINT_CONFLICT
    assert conflict.any() and not first.keypoint_used[conflict].any()
    objs = estimate_objects(dets, car_frame.stereo, car_frame.left, car_frame.right, dimension_fit=EXACT_EDGES)
    assert objs.dimensions_fitted[conflict].all() and objs.keypoint_used[conflict].all()
    iou = {name: iou3d_pairs(np.concatenate([o.location, o.dimensions, o.rotation_y[:, None]], 1), true_box)
           for name, o in (("first", first), ("refit", objs))}
    # measured: 0.48 -> 0.69 (0.61 when the second solve dropped the keypoint again)
    assert np.all(iou["refit"][conflict] > iou["first"][conflict] + 0.15), iou
    # the direction of those rows agrees with the viewpoint (here the truth's, 0.3 rad off)
    assert np.all(np.abs(wrap_angle(objs.alpha[conflict] - dets.alpha[conflict])) < np.pi / 2)


def test_face_viewpoint_turns_only_the_rows_that_disagree_and_keeps_the_box() -> None:
    from geometry.pipeline.objects3d import _face_viewpoint

    n = 3
    loc = np.array([[-3.0, 1.6, 10.0], [2.0, 1.6, 15.0], [4.0, 1.6, 20.0]])
    hwl = np.tile(MEAN_HWL, (n, 1))
    ry = np.array([0.4, -1.0, 2.0])
    objs = estimate_objects(Detections.empty(), STEREO, None, None, align=False, image_size=(1242, 375))
    objs = replace(objs, location=loc, dimensions=hwl, rotation_y=ry, alpha=alpha_from_ry(ry, loc[:, 0], loc[:, 2]),
                   corners=corners_from_boxes(loc, hwl, ry), **{k: np.resize(getattr(objs, k), n) for k in
                                                                ("status", "reason", "align_status")})
    viewpoint = objs.alpha + np.array([np.pi - 0.2, np.pi - 0.2, 0.1])  # rows 0, 1 disagree; row 2 agrees
    out = _face_viewpoint(objs, np.array([0, 2]), viewpoint)  # row 1 is not asked
    np.testing.assert_allclose(wrap_angle(out.rotation_y - ry), [-np.pi, 0.0, 0.0], atol=1e-9)
    assert np.all(np.abs(wrap_angle(out.alpha[[0, 2]] - viewpoint[[0, 2]])) < np.pi / 2)
    # the same box in space: the same eight corners, in another order
    np.testing.assert_allclose(np.sort(out.corners[0], axis=0), np.sort(objs.corners[0], axis=0), atol=1e-9)
    np.testing.assert_allclose(iou3d_pairs(np.concatenate([out.location, hwl, out.rotation_y[:, None]], 1),
                                           np.concatenate([loc, hwl, ry[:, None]], 1)), 1.0, atol=1e-6)
