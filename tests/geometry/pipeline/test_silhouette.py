"""geometry.pipeline.silhouette: label boxes of rounded car bodies lie inside their projected 3D boxes; the
calibrated silhouette removes the depth bias that gives the estimator."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from geometry.kitti.dataset import KittiFolder
from geometry.boxes3d import corners_from_boxes
from geometry.eval.diagnose import DiagnoseAccumulator
from geometry.errors import ShapeError
from geometry.kitti.labels import labels_to_arrays
from geometry.eval.oracle import truth_measurements
from geometry.pipeline.objects3d import estimate_objects
from geometry.pipeline.silhouette import (check_silhouette, fit_box_silhouette_folder, label_right_box, to_label_boxes,
                                 to_projected_boxes)
from geometry.synth.dataset import generate_dataset
from geometry.synth.settings import SynthSettings


@pytest.fixture(scope="module")
def worlds(tmp_path_factory):
    out = {}
    for body in ("car", "box"):
        root = tmp_path_factory.mktemp(f"silhouette_{body}")
        generate_dataset(root, 6, seed=41, val_fraction=0.0, progress=False, settings=SynthSettings(body=body))
        out[body] = root
    return out


def test_projected_and_label_boxes_round_trip_per_class():
    boxes = np.array([[100.0, 50.0, 200.0, 120.0], [10.0, 20.0, 30.0, 60.0]])
    labels = np.array([1, 2])
    sil = np.array([[0.1, 0.02, 0.05, 0.04], [0.0, 0.0, 0.0, 0.0]])
    proj = to_projected_boxes(boxes, labels, sil)
    w = 100.0 / 0.85
    np.testing.assert_allclose(proj[0], [100 - 0.1 * w, 50 - 0.02 * 70 / 0.94, 200 + 0.05 * w, 120 + 0.04 * 70 / 0.94])
    np.testing.assert_allclose(proj[1], boxes[1])
    np.testing.assert_allclose(to_label_boxes(proj, labels, sil), boxes)


@pytest.mark.parametrize("bad", [np.zeros((1, 3)), np.full((1, 4), 0.31), np.full((1, 4), -0.01),
                                 np.array([[np.nan, 0, 0, 0]])])
def test_bad_silhouettes_are_refused(bad):
    with pytest.raises(ShapeError):
        check_silhouette(bad)
    with pytest.raises(ShapeError):
        to_projected_boxes(np.zeros((1, 4)), np.ones(1, dtype=np.int64), bad)
    with pytest.raises(ShapeError, match="labels"):
        to_projected_boxes(np.zeros((1, 4)), np.array([2]), np.zeros((1, 4)))


def test_car_bodies_have_a_silhouette_and_boxes_have_none(worlds):
    car, n_car = fit_box_silhouette_folder(worlds["car"], None, ("Car",), progress=False, min_samples=10)
    box, n_box = fit_box_silhouette_folder(worlds["box"], None, ("Car",), progress=False, min_samples=10)
    assert n_car[0] >= 10 and n_box[0] >= 10
    # rounded corners and sloped ends: each side several % of the projected width inside it
    assert car[0, 0] > 0.04 and car[0, 2] > 0.04 and car[0, 3] > 0.01
    # box bodies fill their projection (pixel-centre rounding only)
    assert np.all(box[0] < 0.02)


def label_measurements(arr, cars, stereo, size):
    """What a network trained on the labels outputs: the projections' keypoints, dimensions and
    viewpoint, but the label boxes (and their right-image boxes, as the training targets define them)."""
    truth = truth_measurements(arr, cars, stereo, size)
    corners = corners_from_boxes(arr["location"][cars], arr["dimensions"][cars], arr["rotation_y"][cars])
    u_left, u_right = stereo.project_left(corners)[..., 0], stereo.project_right(corners)[..., 0]
    bbox = arr["bbox"][cars]
    return replace(truth, boxes_left=bbox, boxes_right=label_right_box(bbox, u_left, u_right, size[0]))


def _coarse_depth_errors(root, silhouette):
    folder = KittiFolder(root)
    rel = []
    for fid in folder.split_ids(None):
        labels = folder.labels(fid)
        arr = labels_to_arrays(labels)
        height = arr["bbox"][:, 3] - arr["bbox"][:, 1] if len(labels) else np.zeros(0)
        cars = np.flatnonzero((arr["type"] == "Car") & (arr["truncated"] <= 0.0) & (arr["occluded"] == 0)
                              & (height >= 25)) if len(labels) else np.zeros(0, np.int64)
        if not cars.size:
            continue
        stereo = folder.calib(fid).stereo
        left = folder.read_left(fid)
        size = (left.shape[1], left.shape[0])
        dets = label_measurements(arr, cars, stereo, size)
        objs = estimate_objects(dets, stereo, None, None, align=False, image_size=size, silhouette=silhouette)
        ok = objs.status == "ok"
        z = arr["location"][cars, 2]
        rel += list((objs.location[ok, 2] - z[ok]) / z[ok])
    return np.array(rel)


def test_the_silhouette_removes_the_depth_bias_of_label_boxes(worlds):
    """A network trained on label boxes predicts them; taken for projected boxes they place the car
    too far (the box looks narrower). With the silhouette fitted on other frames the bias is gone."""
    fit_root = worlds["car"]
    sil, _ = fit_box_silhouette_folder(fit_root, None, ("Car",), progress=False, min_samples=10)
    assert np.all(sil[0, [0, 2]] > 0.04)
    without = _coarse_depth_errors(fit_root, None)
    with_sil = _coarse_depth_errors(fit_root, sil)
    assert without.size >= 10 and with_sil.size >= 0.9 * without.size
    assert np.median(without) > 0.06          # measured about +13 %
    assert abs(np.median(with_sil)) < 0.35 * np.median(without)


def test_ground_truth_projections_need_no_silhouette(worlds):
    """The oracle's measurements are projected boxes: its geometry runs without a silhouette."""
    folder = KittiFolder(worlds["car"])
    fid = folder.split_ids(None)[0]
    arr = labels_to_arrays(folder.labels(fid))
    cars = np.flatnonzero(arr["type"] == "Car")
    stereo = folder.calib(fid).stereo
    left = folder.read_left(fid)
    truth = truth_measurements(arr, cars, stereo, (left.shape[1], left.shape[0]))
    target = label_measurements(arr, cars, stereo, (left.shape[1], left.shape[0]))
    # label boxes are never wider than the projections they come from (pixel-centre rounding aside)
    assert np.all(target.boxes_left[:, 0] >= truth.boxes_left[:, 0] - 1.0)
    assert np.all(target.boxes_left[:, 2] <= truth.boxes_left[:, 2] + 1.0)


def test_diagnose_gives_the_geometry_exact_boxes_through_the_silhouette(worlds):
    """With a silhouette the substituted boxes are label-style; mapped back by the pipeline they
    are the projected boxes again, so perfect measurements still give (near) exact 3D boxes."""
    folder = KittiFolder(worlds["car"])
    sil = np.array([[0.08, 0.01, 0.07, 0.04]])
    acc = DiagnoseAccumulator(("Car",), align=False, silhouette=sil)
    for fid in folder.split_ids(None)[:3]:
        labels = folder.labels(fid)
        arr = labels_to_arrays(labels)
        cars = np.flatnonzero(arr["type"] == "Car")
        stereo = folder.calib(fid).stereo
        left, right = folder.read_left(fid), folder.read_right(fid)
        dets = truth_measurements(arr, cars, stereo, (left.shape[1], left.shape[0]))
        dets = replace(dets, scores=np.linspace(0.99, 0.6, len(dets)),
                       boxes_left=dets.boxes_left * np.float32(1.03))  # wrong boxes: only "boxes" fixes them
        acc.add_frame(dets, labels, stereo, left, right)
    v = acc.summary()["variants"]
    assert v["boxes"]["mean_iou3d_matched"] > 0.9
    assert v["boxes"]["mean_iou3d_matched"] > v["network"]["mean_iou3d_matched"] + 0.1


def test_a_models_own_projected_boxes_replace_the_widened_label_boxes_row_by_row(worlds):
    """Detections with ``projected_boxes_*`` (a box_target="both" model) give the geometry those
    boxes; rows without them (NaN) get their label-style boxes widened by the silhouette. Rescaling
    and clipping carry them; diagnose's ``boxes`` row replaces them by the truth."""
    from geometry.pipeline.objects3d import geometry_boxes

    folder = KittiFolder(worlds["car"])
    fid = folder.split_ids(None)[0]
    labels = folder.labels(fid)
    arr = labels_to_arrays(labels)
    cars = np.flatnonzero(arr["type"] == "Car")
    assert cars.size >= 2
    stereo = folder.calib(fid).stereo
    left, right = folder.read_left(fid), folder.read_right(fid)
    size = (left.shape[1], left.shape[0])
    truth = truth_measurements(arr, cars, stereo, size)
    sil = np.array([[0.08, 0.01, 0.07, 0.04]])
    own = np.arange(len(truth)) % 2 == 0
    nan = np.full_like(truth.boxes_left, np.nan)
    # the label-style boxes are off by 3 %; the rows' own projected boxes are exact
    dets = replace(truth, boxes_left=to_label_boxes(truth.boxes_left * np.float32(1.03), truth.labels, sil),
                   boxes_right=to_label_boxes(truth.boxes_right * np.float32(1.03), truth.labels, sil),
                   projected_boxes_left=np.where(own[:, None], truth.boxes_left, nan),
                   projected_boxes_right=np.where(own[:, None], truth.boxes_right, nan))
    geo_left, geo_right = geometry_boxes(dets, sil)
    np.testing.assert_allclose(geo_left[own], truth.boxes_left[own], atol=1e-4)
    np.testing.assert_allclose(geo_right[~own], truth.boxes_right[~own] * 1.03, rtol=1e-4, atol=1e-2)
    objs = estimate_objects(dets, stereo, None, None, align=False, image_size=size, silhouette=sil)
    z_err = np.abs(objs.location[:, 2] - arr["location"][cars, 2])
    assert np.all(z_err[own] < 0.2) and np.median(z_err[~own]) > 3 * np.max(z_err[own])
    # the pixel transforms keep NaN rows NaN and scale and clip the others
    moved = dets.rescaled(2.0, 2.0).clipped(size[0], size[1])
    assert np.isnan(moved.projected_boxes_left[~own]).all()
    np.testing.assert_allclose(moved.projected_boxes_left[own],
                               np.clip(truth.boxes_left[own] * 2, 0, [size[0] - 1, size[1] - 1] * 2), rtol=1e-6)
    # diagnose: the network's (here 3 % too wide) projected boxes are replaced by the truth
    wrong = replace(dets, scores=np.linspace(0.99, 0.6, len(dets)), projected_boxes_left=truth.boxes_left * np.float32(1.03),
                    projected_boxes_right=truth.boxes_right * np.float32(1.03))
    acc = DiagnoseAccumulator(("Car",), align=False, silhouette=sil)
    acc.add_frame(wrong, labels, stereo, left, right)
    v = acc.summary()["variants"]
    assert v["boxes"]["mean_iou3d_matched"] > 0.9
    assert v["boxes"]["mean_iou3d_matched"] > v["network"]["mean_iou3d_matched"] + 0.1
