"""``stereo-rcnn oracle``: measurements from ground truth, the CLI and its --json layout (docs/GEOMETRY.md section 3)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from geometry.boxes3d import corners_from_boxes
from geometry.calib import KITTI_P2, KITTI_P3, RectifiedStereo
from geometry.kitti.labels import KittiObject
from geometry.eval.oracle import oracle_measurements
from geometry.projection import project_boxes
from geometry.synth.dataset import generate_dataset
from stereo_rcnn.cli import main

STEREO = RectifiedStereo(KITTI_P2, KITTI_P3)
BUCKET_KEYS = {"range_m", "n", "coarse_abs_dz_median", "aligned_abs_dz_median", "rectified_abs_dz_median",
               "disparity_err_px_median", "rectified_iou3d_mean"}


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    out = tmp_path_factory.mktemp("oracle_synth")
    generate_dataset(out, 3, seed=11, val_fraction=0.34, progress=False)
    return out


def car(x, z, ry=0.5, truncated=0.0, occluded=0, kind="Car", box_height=100.0):
    return KittiObject(kind, truncated, occluded, 0.0, (0.0, 0.0, 100.0, box_height), (1.5, 1.6, 4.0), (x, 1.65, z), ry)


def labelled(x, z, ry) -> KittiObject:
    """A Car whose label box is its projected 3D box, a little shrunk (as annotated boxes are)."""
    corners = corners_from_boxes(np.array([[x, 1.65, z]]), np.array([[1.5, 1.6, 4.0]]), np.array([ry]))
    box, _ = project_boxes(STEREO, corners, (1242, 375))
    return KittiObject("Car", 0.0, 0, 0.0, tuple(box[0] + [3.0, 2.0, -3.0, -2.0]), (1.5, 1.6, 4.0), (x, 1.65, z), ry)


def test_keypoints_are_the_training_targets() -> None:
    """The oracle measures the geometry on what the network is trained to output: its keypoints are
    model.targets' (geometry.kitti.label_keypoints, one function), its boxes the projected 3D boxes."""
    from model.targets import frame_targets

    # oblique (two faces: a keypoint), seen from behind (one face: none), and one hidden in part
    labels = [labelled(2.0, 12.0, 0.6), labelled(0.0, 14.0, np.pi / 2), labelled(-1.5, 25.0, 0.0)]
    dets, _ = oracle_measurements(labels, STEREO, (1242, 375), np.random.default_rng(0), 0.0)
    targets = frame_targets(labels, STEREO, (1242, 375))
    assert len(dets) == 3
    np.testing.assert_array_equal(dets.keypoint_corner, targets["keypoint_corner"])
    has = dets.keypoint_corner >= 0
    assert has.any() and not has.all()
    np.testing.assert_allclose(dets.keypoint_u[has], targets["keypoint_u"][has], rtol=1e-6)
    assert np.all(np.isnan(dets.keypoint_u[~has]))
    np.testing.assert_allclose(dets.boundary_u, targets["boundary_u"], rtol=1e-6)
    np.testing.assert_allclose(dets.boxes_left, targets["projected_left"], rtol=1e-6)


def test_measurements_filter_and_noise() -> None:
    labels = [car(-3, 15), car(3, 20, truncated=0.5), car(0, 25, occluded=2), car(2, 30, kind="Van"),
              car(1, 70, box_height=20.0)]
    dets, truth = oracle_measurements(labels, STEREO, (1242, 375), np.random.default_rng(0), 0.0)
    assert len(dets) == 1 and truth["location"][0, 2] == 15
    noisy, _ = oracle_measurements(labels, STEREO, (1242, 375), np.random.default_rng(0), 2.0)
    diff = noisy.boxes_left - dets.boxes_left
    assert 0 < np.abs(diff).max() < 10


def test_oracle_cli_json_layout(dataset, tmp_path) -> None:
    out = tmp_path / "oracle.json"
    rc = main(["oracle", "--data", str(dataset), "--depth-offset", "3", "--seed", "1", "--json", str(out),
               "--no-progress"])
    assert rc == 0
    res = json.loads(out.read_text())
    assert set(res) == {"objects", "overall", "buckets"}
    assert res["objects"] > 0
    assert [b["range_m"] for b in res["buckets"]] == [[0, 20], [20, 40], [40, 80]]
    for b in res["buckets"]:
        assert set(b) == BUCKET_KEYS
    assert sum(b["n"] for b in res["buckets"]) <= res["objects"]
    ov = res["overall"]
    assert BUCKET_KEYS - {"range_m"} <= set(ov)
    assert ov["start_abs_dz_median"] == pytest.approx(3.0)
    # the estimator (exact measurements) and the alignment both recover from the 3 m start
    assert ov["coarse_abs_dz_median"] < 0.01
    assert ov["aligned_abs_dz_median"] < 0.3
    assert ov["rectified_abs_dz_median"] == ov["aligned_abs_dz_median"]
    assert ov["rectified_iou3d_mean"] > 0.6


def test_oracle_split_and_bad_input(dataset, tmp_path, capsys) -> None:
    out = tmp_path / "val.json"
    assert main(["oracle", "--data", str(dataset), "--split", "val", "--json", str(out), "--no-progress"]) == 0
    assert json.loads(out.read_text())["objects"] >= 0
    assert main(["oracle", "--data", str(tmp_path / "missing"), "--no-progress"]) == 2
    assert main(["oracle", "--data", str(dataset), "--depth-offset", "-1", "--no-progress"]) == 2
    assert main(["oracle", "--data", str(dataset), "--split", "nosuchsplit", "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 3 and "stereo-rcnn oracle: error:" in err


def test_oracle_surface_flag_picks_the_alignment_model(dataset, tmp_path) -> None:
    medians = {}
    for surface in ("box", "front"):
        out = tmp_path / f"{surface}.json"
        assert main(["oracle", "--data", str(dataset), "--depth-offset", "3", "--surface", surface,
                     "--json", str(out), "--no-progress"]) == 0
        medians[surface] = json.loads(out.read_text())["overall"]["aligned_abs_dz_median"]
    # car bodies: the paper's SSD alone is biased deep, the front-surface refinement less so
    assert medians["front"] < medians["box"], medians
    with pytest.raises(SystemExit) as exc:  # argparse: usage and a one-line error, exit 2
        main(["oracle", "--data", str(dataset), "--surface", "nosuch", "--no-progress"])
    assert exc.value.code == 2
