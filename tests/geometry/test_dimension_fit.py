"""Width and length from the image extents (geometry/dimension_fit.py, pipeline stage 3b)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from geometry.boxes3d import corners_from_boxes
from geometry.calib import KITTI_P2, KITTI_P3, RectifiedStereo
from geometry.dimension_fit import DimensionFitOptions, fit_dimensions
from geometry.iou3d import iou3d_pairs
from geometry.oracle import oracle_measurements
from geometry.pipeline import estimate_objects
from geometry.records import object_records
from model.data import synth

STEREO = RectifiedStereo(KITTI_P2, KITTI_P3)
MEAN_HWL = np.array([1.53, 1.63, 3.88])  # KITTI's mean car: what a network that learnt no size says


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
    # faces are large in the image (measured: 54 %, 36 %, 7 % of the length error at 10, 18, 28 m)
    fit = fit_dimensions(bl, br, ku, k, used, xz, ry, start, STEREO)
    moved = 1.0 - np.abs(fit.dimensions[:, 2] - hwl[:, 2]) / np.abs(start[:, 2] - hwl[:, 2])
    assert np.all(moved > 0.03) and moved[0] > 0.4 and moved[0] > moved[1] > moved[2], moved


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
    return synth.render_scene(synth.Scene.from_boxes(loc, hwl, ry, seed=3), synth.SynthSettings())


def test_pipeline_recovers_length_from_the_images(car_frame) -> None:
    """Measurements of a perfect network except the size (the class mean): stage 3b must bring
    length and 3D IoU close to the truth; without it the boxes keep the mean car's length."""
    size = (car_frame.left.shape[1], car_frame.left.shape[0])
    dets, truth = oracle_measurements(car_frame.labels, car_frame.stereo, size, np.random.default_rng(0), 0.5)
    assert len(dets) >= 3
    dets = replace(dets, dimensions=np.tile(MEAN_HWL, (len(dets), 1)).astype(np.float32))
    true_box = np.concatenate([truth["location"], truth["dimensions"], truth["rotation_y"][:, None]], 1)
    out = {}
    for name, opts in (("fit", DimensionFitOptions()), ("off", DimensionFitOptions(enabled=False))):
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
