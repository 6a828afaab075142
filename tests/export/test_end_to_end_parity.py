"""End to end, torch against ONNX: ``predict --checkpoint`` and ``predict --model`` (the /detect
pipeline) on frames with cars cut by the right and bottom borders agree on boxes, keypoints, 3D
locations and on what they leave out. Raw-output parity (export/parity.py) is in network pixels;
this is the join after it: rescaling, clipping to the submitted image, the geometry."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from geometry.synth.dataset import write_frame
from geometry.synth.render import render_scene
from geometry.synth.scenes import Scene
from geometry.synth.settings import SynthSettings
from model.checkpoint import load_checkpoint
from service.inference.detector import Detector
from stereo_rcnn.cli import main

SETTINGS = SynthSettings(image_scale=0.5)  # 621x188
FB_M_PX = 0.5 * 721.5377 * 0.5327  # f b of the scaled KITTI cameras
# (x, y, z, ry): cut by the right border, by the bottom border, by both, and one inside
CARS = [(7.5, 1.65, 9.0, 0.4), (0.5, 1.65, 3.6, 1.4), (3.0, 1.65, 3.8, -0.3), (-3.0, 1.65, 16.0, 2.0)]


def _frames(root: Path, trained_on: Path) -> Path:
    """Two hand-made frames with cars cut by the borders, and the fixture model's own training
    frames (a 30-iteration tiny model detects little elsewhere; there it finds cars at the borders)."""
    for sub in ("image_2", "image_3", "label_2", "calib"):
        (root / "training" / sub).mkdir(parents=True, exist_ok=True)
    ids = []
    for i, shift in enumerate((0.0, 0.6)):
        loc = np.array([[x + shift, y, z] for x, y, z, _ in CARS])
        scene = Scene.from_boxes(loc, np.tile([[1.52, 1.63, 3.9]], (len(CARS), 1)), np.array([c[3] for c in CARS]),
                                 seed=i)
        write_frame(root, f"{i:06d}", render_scene(scene, SETTINGS))
        ids.append(f"{i:06d}")
    for src in sorted((trained_on / "training" / "image_2").glob("*.png")):
        new = f"{len(ids):06d}"
        for sub, ext in (("image_2", "png"), ("image_3", "png"), ("label_2", "txt"), ("calib", "txt")):
            shutil.copy(trained_on / "training" / sub / f"{src.stem}.{ext}", root / "training" / sub / f"{new}.{ext}")
        ids.append(new)
    (root / "ImageSets").mkdir(exist_ok=True)
    (root / "ImageSets" / "val.txt").write_text("\n".join(ids) + "\n")
    return root


@pytest.fixture(scope="module")
def both_paths(exported, tmp_path_factory) -> dict:
    tmp = tmp_path_factory.mktemp("e2e")
    data = _frames(tmp / "data", exported["calibration"])
    for flag, path, out in (("--checkpoint", exported["checkpoint"], "torch"), ("--model", exported["fp32"], "onnx")):
        assert main(["predict", flag, str(path), "--data", str(data), "--out", str(tmp / out)]) == 0
    return {"data": data, "torch": tmp / "torch", "onnx": tmp / "onnx"}


# A solved box whose projection lands far from the 2D box it was solved from is the answer to
# inconsistent measurements (a 30-iteration model's; on these frames the alignment halves most
# depths): several yaw/position pairs fit them about equally, and the 1e-7 differences between the
# two runtimes may pick another. Its depth must still agree; its position is compared only where
# the projected box spans the measured one to a fifth of the box's size.
CONSISTENT_FRACTION = 0.2


def _fits_its_box(corners_uv: np.ndarray, box: np.ndarray, width: int, height: int) -> bool:
    """The 8 projected corners (8, 2), clipped to the image, span ``box`` (x1 y1 x2 y2)."""
    box = np.asarray(box, dtype=np.float64)
    lo = np.clip(corners_uv.min(axis=0), 0, [width - 1, height - 1])
    hi = np.clip(corners_uv.max(axis=0), 0, [width - 1, height - 1])
    size = max(box[2] - box[0], box[3] - box[1])
    return bool(np.abs(np.r_[lo, hi] - box).max() <= CONSISTENT_FRACTION * size)


def _docs(folder: Path) -> list[dict]:
    return [json.loads(p.read_text()) for p in sorted(folder.glob("*.json")) if p.name != "predict.json"]


def test_the_frames_exercise_the_borders(both_paths, exported) -> None:
    """Without clipping the ONNX path would report boxes past the image: the raw graph outputs,
    mapped to the submitted pixels, reach beyond it on these frames (so the test below can fail)."""
    import cv2

    detector = Detector(exported["fp32"], intra_op_threads=1)
    left = cv2.imread(str(both_paths["data"] / "training/image_2/000000.png"))[:, :, ::-1]
    right = cv2.imread(str(both_paths["data"] / "training/image_3/000000.png"))[:, :, ::-1]
    h, w = left.shape[:2]
    pol = detector.info.input_policy
    new_w, new_h = pol.resized_size(w, h)
    raw = detector.run_network(pol.to_tensor(left), pol.to_tensor(right)).rescaled(w / new_w, h / new_h)
    assert len(raw) > 0
    past = (raw.boxes_left[:, 2] > w - 1) | (raw.boxes_left[:, 3] > h - 1) | (raw.boxes_right[:, 3] > h - 1)
    assert past.any()


def test_torch_and_onnx_agree_after_the_geometry(both_paths) -> None:
    torch_docs, onnx_docs = _docs(both_paths["torch"]), _docs(both_paths["onnx"])
    assert len(torch_docs) == len(onnx_docs) == 6
    n_objects = n_fitting = 0
    at_border = 0
    for t_doc, o_doc in zip(torch_docs, onnx_docs):
        w, h = t_doc["image"]["width"], t_doc["image"]["height"]
        assert o_doc["image"] == t_doc["image"]
        t_all = t_doc["objects"] + t_doc["dropped"]
        o_all = o_doc["objects"] + o_doc["dropped"]
        assert len(t_doc["objects"]) == len(o_doc["objects"]) and len(t_all) == len(o_all)
        for t, o in zip(sorted(t_all, key=lambda r: -r["score"]), sorted(o_all, key=lambda r: -r["score"])):
            # network pixels are 0.5x these: 0.05 px of raw parity is 0.1 px here, plus rounding
            np.testing.assert_allclose(o["box_left"], t["box_left"], atol=0.15)
            np.testing.assert_allclose(o["box_right"], t["box_right"], atol=0.15)
            for box in (o["box_left"], o["box_right"]):
                assert 0 <= box[0] <= box[2] <= w - 1 and 0 <= box[1] <= box[3] <= h - 1
            at_border += int(o["box_left"][2] == w - 1 or o["box_left"][3] == h - 1)
            assert ("location" in o) == ("location" in t)
            if "location" in o:
                n_objects += 1
                assert o["keypoints"]["perspective_corner"] == t["keypoints"]["perspective_corner"]
                np.testing.assert_allclose(o["keypoints"]["perspective_u"], t["keypoints"]["perspective_u"],
                                           atol=0.15)
                np.testing.assert_allclose(o["keypoints"]["boundary_u"], t["keypoints"]["boundary_u"], atol=0.15)
                # the same pixels to 0.1 px: the depth agrees to what 0.1 px of disparity is there
                z = t["location"][2]
                assert abs(o["location"][2] - z) <= 0.05 + 0.1 * z * z / FB_M_PX, (o["location"], t["location"])
                if _fits_its_box(np.array(t["corners_left"]), t["box_left"], w, h):
                    n_fitting += 1
                    np.testing.assert_allclose(o["location"][:2], t["location"][:2], atol=0.05 + 0.01 * z)
            else:
                assert o["status"] == t["status"]
    assert n_objects >= 1 and n_fitting >= 1 and at_border >= 2
    torch_lines = sorted((both_paths["torch"]).glob("*.txt"))
    onnx_lines = sorted((both_paths["onnx"]).glob("*.txt"))
    assert [len(p.read_text().splitlines()) for p in torch_lines] == [len(p.read_text().splitlines())
                                                                       for p in onnx_lines]


def test_the_3d_boxes_agree_with_the_bounds_open(both_paths, exported) -> None:
    """The geometry of every detection, reported or not: both paths with the plausibility bounds
    opened (a barely trained model's boxes are mostly implausible) give the same 3D boxes, and the
    torch path's detections are the service's after its rescale and clip."""
    from geometry.kitti.dataset import KittiFolder
    from geometry.pipeline.objects3d import estimate_objects
    from geometry.pipeline.plausibility import PlausibilityBounds
    from model.predict import detect

    wide = PlausibilityBounds(max_depth_m=1e5, lateral_margin_m=1e5, ground_y_m=None, dimension_ratio=(0.0, np.inf))
    model, cfg, _ = load_checkpoint(exported["checkpoint"])
    detector = Detector(exported["fp32"], intra_op_threads=1)
    folder = KittiFolder(both_paths["data"])
    solved = fitting = 0
    for fid in folder.split_ids("val"):
        left, right, stereo = folder.read_left(fid), folder.read_right(fid), folder.calib(fid).stereo
        h, w = left.shape[:2]
        dets = detect(model, cfg, left, right, stereo.fx)
        torch_objs = estimate_objects(dets, stereo, left, right, bounds=wide,
                                      dimension_priors=np.asarray(cfg.dimension_priors))
        served = detector.detect(left, right, stereo, bounds=wide)
        assert len(served.detections) == len(dets)
        if not len(dets):
            continue
        order_t, order_o = np.argsort(-dets.scores), np.argsort(-served.detections.scores)
        for name in ("boxes_left", "boxes_right", "keypoint_u", "boundary_u"):
            np.testing.assert_allclose(getattr(served.detections, name)[order_o], getattr(dets, name)[order_t],
                                       atol=0.1)
        assert dets.boxes_left[:, 2].max() <= w - 1 and dets.boxes_left[:, 3].max() <= h - 1
        assert np.all((dets.keypoint_score > 0) & (dets.keypoint_score <= 1))
        st_t, st_o = torch_objs.status[order_t], served.objects.status[order_o]
        np.testing.assert_array_equal(st_o, st_t)
        ok = st_t == "ok"
        solved += int(ok.sum())
        z = torch_objs.location[order_t][ok, 2]
        np.testing.assert_allclose(served.objects.location[order_o][ok, 2], z, atol=0.05, rtol=1e-3)
        uv = stereo.project_left(torch_objs.corners[order_t][ok].reshape(-1, 3)).reshape(-1, 8, 2)
        fits = np.array([_fits_its_box(c, b, w, h) for c, b in zip(uv, dets.boxes_left[order_t][ok])], bool)
        fitting += int(fits.sum())
        np.testing.assert_allclose(served.objects.location[order_o][ok][fits, :2],
                                   torch_objs.location[order_t][ok][fits, :2], atol=0.05, rtol=1e-3)
    assert solved >= 2 and fitting >= 1
