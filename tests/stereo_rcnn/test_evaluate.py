"""``stereo-rcnn evaluate`` on KITTI-layout folders: output layout, missing files, bad input."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pytest

from geometry.calib import KITTI_P2, KITTI_P3, RectifiedStereo
from geometry.eval.kitti_eval import evaluate, evaluate_folders, right_boxes_from_labels
from geometry.kitti.dataset import png_size
from geometry.kitti.labels import KittiObject, format_labels
from stereo_rcnn.cli import main

IMAGE_SIZE = (1242, 375)
N_FRAMES, PER_FRAME = 9, 5  # 45 cars: >= 41 in every difficulty


def _car(frame: int, slot: int) -> KittiObject:
    x1 = 50.0 + 200.0 * slot
    return KittiObject("Car", 0.0, 0, -0.5, (x1, 150.0 + frame, x1 + 60.0, 200.0 + frame), (1.5, 1.6, 4.0),
                       (-12.5 + 5.0 * slot, 1.6, 20.0 + frame), 0.3)


@pytest.fixture()
def dataset(tmp_path: Path) -> tuple[Path, Path, list[list[KittiObject]]]:
    root, pred = tmp_path / "data", tmp_path / "pred"
    train = root / "training"
    for sub in ("image_2", "image_3", "label_2", "calib"):
        (train / sub).mkdir(parents=True)
    (root / "ImageSets").mkdir()
    pred.mkdir()
    png = cv2.imencode(".png", np.zeros((IMAGE_SIZE[1], IMAGE_SIZE[0], 3), np.uint8))[1].tobytes()
    calib = RectifiedStereo(KITTI_P2, KITTI_P3).to_kitti_calib().to_text()
    frames = []
    for f in range(N_FRAMES):
        fid = f"{f:06d}"
        gts = [_car(f, s) for s in range(PER_FRAME)]
        gts.append(KittiObject("DontCare", -1.0, -1, -10.0, (1100.0, 100.0, 1200.0, 150.0), (-1.0, -1.0, -1.0),
                               (-1000.0, -1000.0, -1000.0), -10.0))
        frames.append(gts)
        (train / "image_2" / f"{fid}.png").write_bytes(png)
        (train / "image_3" / f"{fid}.png").write_bytes(png)
        (train / "calib" / f"{fid}.txt").write_text(calib)
        (train / "label_2" / f"{fid}.txt").write_text(format_labels(gts))
        dets = [replace(o, score=0.9 - 0.01 * s) for s, o in enumerate(gts[:PER_FRAME])]
        (pred / f"{fid}.txt").write_text(format_labels(dets))
        rights = right_boxes_from_labels(dets, KITTI_P3, IMAGE_SIZE)
        records = [{"class": "Car", "score": d.score, "box_left": list(d.bbox), "box_right": r.tolist()}
                   for d, r in zip(dets, rights)]
        (pred / f"{fid}.json").write_text(json.dumps({"frame_id": fid, "objects": records}))
    (root / "ImageSets" / "val.txt").write_text("".join(f"{f:06d}\n" for f in range(N_FRAMES)))
    return root, pred, frames


def test_cli_prints_tables_and_writes_the_design_json(dataset, tmp_path, capsys):
    root, pred, _ = dataset
    out = tmp_path / "metrics.json"
    rc = main(["evaluate", "--gt", str(root), "--split", "val", "--pred", str(pred), "--json", str(out),
               "--no-progress"])
    assert rc == 0
    text = capsys.readouterr().out
    for label in ("AP_2d (IoU=0.7)", "AP_2d stereo (IoU=0.7)", "AOS", "AP_bv (IoU=0.5)", "AP_3d (IoU=0.7)",
                  "Easy", "Mode", "Hard", "R40", "R11"):
        assert label in text
    data = json.loads(out.read_text())
    assert list(data) == ["Car"]
    assert list(data["Car"]) == ["R40", "R11"]
    keys = ["2d@0.7", "aos", "bev@0.7", "bev@0.5", "3d@0.7", "3d@0.5", "stereo2d@0.7"]
    for sampling in ("R40", "R11"):
        assert list(data["Car"][sampling]) == keys
        for key in keys:
            assert data["Car"][sampling][key] == pytest.approx([100.0] * 3), (sampling, key)


def test_folders_agree_with_in_memory_evaluation(dataset):
    root, pred, frames = dataset
    (pred / "000004.txt").unlink()  # missing = no detections
    (pred / "000004.json").unlink()
    (pred / "000005.txt").write_text("")  # empty = no detections
    (pred / "000005.json").write_text("[]")
    res = evaluate_folders(root, pred, split="val")
    dets = [[replace(o, score=0.9 - 0.01 * s) for s, o in enumerate(fr[:PER_FRAME])] for fr in frames]
    dets[4], dets[5] = [], []
    rights = [right_boxes_from_labels(d, KITTI_P3, IMAGE_SIZE) for d in dets]
    expect = evaluate(frames, dets, pred_right_boxes=rights, calibs=[KITTI_P3] * N_FRAMES,
                      image_sizes=[IMAGE_SIZE] * N_FRAMES)
    assert res == expect
    assert res["Car"]["R40"]["3d@0.7"][1] < 100.0  # 10 cars were missed


def test_without_json_there_is_no_stereo_ap(dataset):
    root, pred, _ = dataset
    for js in pred.glob("*.json"):
        js.unlink()
    res = evaluate_folders(root, pred, split="val")
    assert res["Car"]["R40"]["stereo2d@0.7"] is None
    assert res["Car"]["R40"]["2d@0.7"] == pytest.approx([100.0] * 3)


def _run(capsys, *argv) -> tuple[int, str]:
    rc = main(["evaluate", *argv, "--no-progress"])
    return rc, capsys.readouterr().err


def test_bad_input_exits_2_with_one_line(dataset, tmp_path, capsys):
    root, pred, _ = dataset
    rc, err = _run(capsys, "--gt", str(root), "--pred", str(tmp_path / "nope"))
    assert rc == 2 and "prediction folder not found" in err and err.count("\n") == 1
    rc, err = _run(capsys, "--gt", str(tmp_path / "nodata"), "--pred", str(pred))
    assert rc == 2 and err.count("\n") == 1
    rc, err = _run(capsys, "--gt", str(root), "--split", "nosuchsplit", "--pred", str(pred))
    assert rc == 2 and "nosuchsplit" in err
    # a result line without a score
    (pred / "000002.txt").write_text("Car 0 0 0 1 2 3 4 1.5 1.6 4 0 1.6 20 0\n")
    rc, err = _run(capsys, "--gt", str(root), "--split", "val", "--pred", str(pred))
    assert rc == 2 and "000002.txt:1" in err and err.count("\n") == 1
    (pred / "000002.txt").write_text("Car 0 0 zero 1 2 3 4 1.5 1.6 4 0 1.6 20 0 0.5\n")
    rc, err = _run(capsys, "--gt", str(root), "--split", "val", "--pred", str(pred))
    assert rc == 2 and "000002.txt:1" in err
    (pred / "000002.txt").write_text("")
    (pred / "000002.json").write_text("{not json")
    rc, err = _run(capsys, "--gt", str(root), "--split", "val", "--pred", str(pred))
    assert rc == 2 and "000002.json" in err
    (pred / "000002.json").write_text(json.dumps([{"box_right": [1, 2, 3, 4]}]))  # 1 record, 0 lines
    rc, err = _run(capsys, "--gt", str(root), "--split", "val", "--pred", str(pred))
    assert rc == 2 and "1 records but 0 lines" in err
    (pred / "000002.json").unlink()
    (root / "training" / "label_2" / "000003.txt").unlink()
    rc, err = _run(capsys, "--gt", str(root), "--split", "val", "--pred", str(pred))
    assert rc == 2 and "000003.txt" in err


def test_png_size_reads_the_header(tmp_path):
    path = tmp_path / "x.png"
    cv2.imwrite(str(path), np.zeros((37, 53, 3), np.uint8))
    assert png_size(path) == (53, 37)
    jpg = tmp_path / "x.jpg"
    cv2.imwrite(str(jpg), np.zeros((20, 30, 3), np.uint8))
    assert png_size(jpg) == (30, 20)
