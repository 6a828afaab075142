"""The 3D pipeline (estimator -> alignment -> rectify) and its output records."""

from __future__ import annotations

import json

import numpy as np
import pytest

from geometry.pipeline.alignment import AlignmentOptions
from geometry.boxes3d import corners_from_boxes, wrap_angle
from geometry.calib import KITTI_P2, KITTI_P3, RectifiedStereo
from geometry.detections import Detections
from geometry.errors import ShapeError
from geometry.pipeline.estimator import estimate_boxes
from geometry.kitti.labels import parse_label_line
from geometry.eval.oracle import oracle_measurements
from geometry.pipeline.objects3d import ALIGN_DISABLED, estimate_objects, scale_along_ray
from geometry.kitti.records import kitti_lines, object_records
from geometry.pipeline.surface_alignment import FrontSurfaceOptions
from geometry.synth.render import render_scene
from geometry.synth.scenes import Scene
from geometry.synth.settings import SynthSettings

SECTION5_KEYS = {"class", "score", "score_3d", "depth_interval_m", "box_left", "box_right", "keypoints", "dimensions", "location", "rotation_y",
                 "alpha", "depth_coarse", "aligned", "corners", "estimate"}


@pytest.fixture(scope="module")
def frame():
    loc = np.array([[-4.0, 1.65, 9.0], [3.5, 1.7, 16.0], [-3.0, 1.6, 27.0]])
    hwl = np.array([[1.5, 1.7, 4.2], [1.45, 1.6, 3.9], [1.55, 1.75, 4.4]])
    ry = np.array([0.4, -1.2, 2.5])
    settings = SynthSettings(body="box")  # box bodies: the exact model of the alignment
    return render_scene(Scene.from_boxes(loc, hwl, ry, seed=5), settings)


def detections_of(frame, rng=None, noise_px=0.0):
    size = (frame.left.shape[1], frame.left.shape[0])
    dets, truth = oracle_measurements(frame.labels, frame.stereo, size, rng or np.random.default_rng(0), noise_px)
    return dets, truth


def box_reprojection_px(stereo, loc, hwl, ry, dets):
    """Mean |edge error| (px) of the boxes the 3D boxes project to, against the measured boxes."""
    c = corners_from_boxes(loc, hwl, ry)
    errs = []
    for uv, meas in ((stereo.project_left(c), dets.boxes_left), (stereo.project_right(c), dets.boxes_right)):
        box = np.concatenate([uv.min(1), uv.max(1)], 1)
        errs.append(np.abs(box - meas))
    return np.concatenate(errs, 1).mean(1)


def test_pipeline_aligns_from_3m_off_and_rectifies(frame) -> None:
    dets, truth = detections_of(frame)
    assert len(dets) == 3
    z_true = truth["location"][:, 2]
    start = z_true + np.array([3.07, -3.07, 3.07])
    # box bodies have no recess: the correction calibrated on car bodies would put them 4 cm near
    exact = AlignmentOptions(front=FrontSurfaceOptions(residual_recess_m=0.0))
    objs = estimate_objects(dets, frame.stereo, frame.left, frame.right, z_init_m=start, z_start_m=start,
                            alignment_options=exact)
    assert objs.aligned.all() and np.all(objs.status == "ok")
    err = np.abs(objs.location[:, 2] - z_true)
    assert err[:2].max() < 0.05 and err[2] < 0.4, err
    # exact measurements: the coarse box is already right, and rectify keeps the pose consistent
    np.testing.assert_allclose(objs.depth_coarse, z_true, atol=1e-3)
    assert np.abs(wrap_angle(objs.rotation_y - truth["rotation_y"])).max() < 0.02
    np.testing.assert_allclose(objs.corners, corners_from_boxes(objs.location, objs.dimensions, objs.rotation_y))
    assert set(objs.timing_ms) == {"estimate", "align"}


def test_rectify_keeps_z_and_improves_the_fit(frame) -> None:
    """An aligned depth off the truth by 0.4 m: scaling x, y along the ray keeps the box centre's
    projection; re-solving x, y, theta with z held fits the boxes better and leaves z alone."""
    dets, truth = detections_of(frame, np.random.default_rng(1), noise_px=0.3)
    stereo = frame.stereo
    hwl = truth["dimensions"]
    coarse = estimate_boxes(dets.boxes_left, dets.boxes_right, dets.keypoint_u, dets.keypoint_corner, hwl,
                            dets.alpha, stereo, (frame.left.shape[1], frame.left.shape[0]))
    z_al = coarse.location[:, 2] + np.array([0.4, -0.4, 0.4])
    scaled = scale_along_ray(coarse.location, z_al, stereo)
    state0 = np.concatenate([scaled, coarse.rotation_y[:, None]], 1)
    rect = estimate_boxes(dets.boxes_left, dets.boxes_right, dets.keypoint_u, dets.keypoint_corner, hwl, dets.alpha,
                          stereo, (frame.left.shape[1], frame.left.shape[0]), z_fixed=z_al, state_init=state0)
    np.testing.assert_array_equal(rect.location[:, 2], z_al)
    before = box_reprojection_px(stereo, scaled, hwl, coarse.rotation_y, dets)
    after = box_reprojection_px(stereo, rect.location, hwl, rect.rotation_y, dets)
    assert np.all(after < before), (before, after)
    # scaling along the ray keeps where the bottom centre projects
    np.testing.assert_allclose(stereo.project_left(scaled), stereo.project_left(coarse.location), atol=1e-9)


def test_without_alignment_no_images_needed(frame) -> None:
    dets, truth = detections_of(frame)
    objs = estimate_objects(dets, frame.stereo, None, None, align=False, image_size=(1242, 375))
    assert not objs.aligned.any() and np.all(objs.align_status == ALIGN_DISABLED)
    np.testing.assert_allclose(objs.location, truth["location"], atol=1e-3)
    np.testing.assert_array_equal(objs.depth_coarse, objs.location[:, 2])
    with pytest.raises(ShapeError):
        estimate_objects(dets, frame.stereo, None, None, align=True, image_size=(1242, 375))
    with pytest.raises(ShapeError):
        estimate_objects(dets, frame.stereo, frame.left, frame.right[:, :-2])


def test_records_follow_section5_and_kitti_lines(frame) -> None:
    dets, truth = detections_of(frame)
    bad = Detections(**{**{k: getattr(dets, k) for k in dets.__dataclass_fields__},
                        "boxes_left": np.concatenate([dets.boxes_left[:2], [[np.nan, 0, 10, 10]]]),
                        "keypoint_u": np.array([np.nan, *dets.keypoint_u[1:]])})
    objs = estimate_objects(bad, frame.stereo, frame.left, frame.right)
    recs = object_records(bad, objs, ["Car"])
    assert len(recs) == 2  # the object with a NaN box is left out
    for rec in recs:
        assert set(rec) == SECTION5_KEYS
        assert set(rec["keypoints"]) == {"perspective_u", "perspective_corner", "boundary_u"}
        assert set(rec["dimensions"]) == {"height", "width", "length"}
        assert len(rec["corners"]) == 8 and all(len(c) == 3 for c in rec["corners"])
        assert rec["class"] == "Car" and isinstance(rec["aligned"], bool)
    json.dumps(recs, allow_nan=False)
    assert recs[0]["keypoints"]["perspective_u"] is None  # no keypoint: null, not NaN
    lines = kitti_lines(bad, objs, ["Car"])
    assert len(lines) == 2
    for line, i in zip(lines, range(2)):
        assert len(line.split()) == 16
        obj = parse_label_line(line)
        np.testing.assert_allclose(obj.location, objs.location[i])
        assert obj.score == pytest.approx(float(bad.scores[i]))
        assert obj.rotation_y == pytest.approx(objs.rotation_y[i])
    empty = estimate_objects(Detections.empty(), frame.stereo, frame.left, frame.right)
    assert object_records(Detections.empty(), empty, ["Car"]) == []
    assert kitti_lines(Detections.empty(), empty, ["Car"]) == []
    with pytest.raises(ShapeError):
        object_records(dets[:1], objs, ["Car"])


def test_full_calib_translation_changes_locations() -> None:
    """P2's translation is used: the same pixels give locations ~6 cm apart with and without it."""
    plain = RectifiedStereo(np.hstack([KITTI_P2[:, :3], np.zeros((3, 1))]),
                            np.hstack([KITTI_P3[:, :3], (KITTI_P3[:, 3] - KITTI_P2[:, 3])[:, None]]))
    kitti = RectifiedStereo(KITTI_P2, KITTI_P3)
    dets = Detections(scores=[0.9], labels=[1], boxes_left=[[600, 170, 700, 230]], boxes_right=[[570, 170, 670, 230]],
                      dimensions=[[1.5, 1.6, 3.9]], alpha=[-1.4], keypoint_u=[640.0], keypoint_corner=[1],
                      boundary_u=[[600, 700]])
    a = estimate_objects(dets, kitti, None, None, align=False, image_size=(1242, 375))
    b = estimate_objects(dets, plain, None, None, align=False, image_size=(1242, 375))
    assert 0.03 < np.linalg.norm(a.location - b.location) < 0.2


def test_garbage_detections_never_raise_or_warn() -> None:
    """Random boxes, keypoints, dimensions and viewpoints (many impossible): every row gets a
    status, ok rows are finite, records are JSON-safe, and numpy emits no warning."""
    import warnings

    rng = np.random.default_rng(0)
    n = 300
    x1, y1 = rng.uniform(-50, 1300, n), rng.uniform(-20, 380, n)
    w, h = rng.uniform(-5, 400, n), rng.uniform(-5, 200, n)
    bl = np.c_[x1, y1, x1 + w, y1 + h]
    shift = rng.uniform(-10, 150, n)
    br = bl - np.c_[shift, np.zeros(n), shift, np.zeros(n)]
    dets = Detections(scores=np.ones(n), labels=np.ones(n, dtype=np.int64), boxes_left=bl, boxes_right=br,
                      dimensions=rng.uniform(-0.5, 5, (n, 3)), alpha=rng.uniform(-7, 7, n),
                      keypoint_u=rng.uniform(-50, 1300, n), keypoint_corner=rng.integers(-1, 5, n),
                      boundary_u=np.c_[x1 + rng.uniform(-20, 50, n), x1 + w + rng.uniform(-50, 20, n)])
    left = rng.integers(0, 256, (375, 1242, 3), dtype=np.uint8)
    right = rng.integers(0, 256, (375, 1242, 3), dtype=np.uint8)
    stereo = RectifiedStereo(KITTI_P2, KITTI_P3)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        objs = estimate_objects(dets, stereo, left, right)
        recs = object_records(dets, objs, ["Car"])
    assert set(np.unique(objs.status)) <= {"ok", "not_converged", "invalid_input", "implausible"}
    assert {"ok", "invalid_input"} <= set(np.unique(objs.status))
    ok = objs.status == "ok"
    assert np.all(np.isfinite(objs.location[ok])) and np.all(np.isfinite(objs.corners[ok]))
    assert len(recs) == int(objs.valid.sum())
    json.dumps(recs, allow_nan=False)


def test_the_near_demo_car_with_a_wrong_keypoint_stays_where_it_is() -> None:
    """The nearest car of the demo pair (service/demo, true depth 7.14 m), cut by the bottom border,
    as the lite-synthetic-6000 network detects it (its boxes, dimensions and viewpoint, submitted
    pixels). With its keypoint on a wrong corner, or 200 px from where it is, the estimator used to
    put the car at 12.7 m with a 10 px box misfit, and alignment found too few pixels on that box to
    correct it: the 11.45 m a shorter-trained model reported. The conflict check drops the keypoint."""
    import cv2

    from geometry.calib import read_calib
    from service.settings import demo_dir

    d = demo_dir()
    left = np.ascontiguousarray(cv2.imread(str(d / "left.png"))[:, :, ::-1])
    right = np.ascontiguousarray(cv2.imread(str(d / "right.png"))[:, :, ::-1])
    stereo = read_calib(d / "calib.txt").stereo
    base = dict(scores=[0.9994], labels=[1], boxes_left=[[881.1, 172.8, 1141.2, 374.0]],
                boxes_right=[[823.5, 172.8, 1088.9, 374.0]], dimensions=[[1.638, 1.625, 3.855]], alpha=[-1.4317],
                boundary_u=[[885.75, 1136.52]])
    z_true = 7.14
    for corner, u in ((2, 1117.95), (1, 1117.95), (3, 1117.95), (0, 1117.95), (2, 900.0)):
        dets = Detections(**base, keypoint_u=[u], keypoint_corner=[corner])
        objs = estimate_objects(dets, stereo, left, right)
        assert objs.status[0] == "ok", (corner, u, objs.reason)
        assert abs(objs.location[0, 2] - z_true) <= 0.1 * z_true, (corner, u, objs.location[0])
        assert objs.edges_used[0, 3] == False  # noqa: E712  the bottom edge is the border's
        assert objs.keypoint_used[0] == (corner == 2 and u > 1000)
    # the check is what fixes the estimator: without it the coarse box is at 12.7 m (the denser
    # alignment grid now finds enough pixels to pull even that one back, to 6.5 m)
    from geometry.pipeline.estimator import EstimatorOptions
    dets = Detections(**base, keypoint_u=[1117.95], keypoint_corner=[1])
    unchecked = EstimatorOptions(keypoint_conflict_px=np.inf)
    objs = estimate_objects(dets, stereo, left, right, estimator_options=unchecked)
    assert abs(objs.depth_coarse[0] - z_true) > 0.5 * z_true
    assert abs(estimate_objects(dets, stereo, left, right).depth_coarse[0] - z_true) <= 0.1 * z_true


def test_implausible_boxes_are_dropped_with_the_reason(frame) -> None:
    """A detection whose geometry cannot be a car (dimensions 3x the prior, a right box that puts
    it 100s of metres away) is never reported; dropped_records says why; the rest are kept."""
    from geometry.kitti.records import dropped_records

    dets, truth = detections_of(frame)
    n = len(dets)
    dims = dets.dimensions.copy()
    dims[0] = dims[0] * 3.0
    bl, br = dets.boxes_left.copy(), dets.boxes_right.copy()
    bl[1], br[1] = [600.0, 180.0, 603.0, 182.0], [599.9, 180.0, 602.9, 182.0]  # 2 px high: ~500 m away
    bad = Detections(**{**{f: getattr(dets, f) for f in ("scores", "labels", "alpha", "keypoint_u",
                                                         "keypoint_corner", "boundary_u")},
                        "dimensions": dims, "boxes_left": bl, "boxes_right": br})
    priors = np.array([[1.52, 1.63, 3.88]])
    objs = estimate_objects(bad, frame.stereo, frame.left, frame.right, dimension_priors=priors)
    assert list(objs.status) == ["implausible", "implausible", "ok"], objs.reason
    assert "depth" in objs.reason[1]
    recs = object_records(bad, objs, ["Car"])
    dropped = dropped_records(bad, objs, ["Car"])
    assert len(recs) == 1 and len(dropped) == 2 and len(kitti_lines(bad, objs, ["Car"])) == 1
    assert [r["status"] for r in dropped] == ["implausible", "implausible"]
    assert dropped[0]["reason"] == objs.reason[0] and "depth" in dropped[1]["reason"]
    assert recs[0]["estimate"]["keypoint_used"] in (True, False)
    json.dumps({"objects": recs, "dropped": dropped}, allow_nan=False)
    assert n == 3
