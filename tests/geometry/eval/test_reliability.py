"""Calibration of ``score_3d`` (ECE, AUROC in equal-count bins) and depth-interval coverage of a
``predict`` folder (:mod:`geometry.eval.reliability`, ``evaluate --reliability``)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from geometry.eval.reliability import reliability, trust_report
from geometry.kitti.labels import KittiObject, format_labels
from stereo_rcnn.cli import main


def test_a_calibrated_score_has_a_small_ece_and_an_overconfident_one_a_large_one() -> None:
    rng = np.random.default_rng(0)
    p = rng.uniform(0, 1, 20000)
    right = rng.uniform(0, 1, p.size) < p
    calibrated = reliability(p, right)
    assert len(calibrated["bins"]) == 10 and all(b["boxes"] == 2000 for b in calibrated["bins"])
    assert calibrated["ece"] < 0.02 and calibrated["auroc"] > 0.8
    over = reliability(np.sqrt(p), right)  # same ranking, every score pushed up
    assert over["ece"] > 0.1 and over["auroc"] == pytest.approx(calibrated["auroc"])
    constant = reliability(np.full(p.size, right.mean()), right)  # calibrated, useless
    assert constant["ece"] < 0.01 and constant["auroc"] == pytest.approx(0.5)


def _car(slot: int, z: float) -> KittiObject:
    x1 = 50.0 + 200.0 * slot
    return KittiObject("Car", 0.0, 0, -0.5, (x1, 150.0, x1 + 60.0, 200.0), (1.5, 1.6, 4.0), (-12.5 + 5.0 * slot, 1.6, z), 0.3)


def _record(car: KittiObject, score_3d: float, dz: float, interval: list[float] | None) -> dict:
    h, w, l = car.dimensions
    x, y, z = car.location
    return {"class": "Car", "score": 0.9, "score_3d": score_3d, "box_left": list(car.bbox),
            "location": [x, y, z + dz], "dimensions": {"height": h, "width": w, "length": l},
            "rotation_y": car.rotation_y, "depth_interval_m": interval}


@pytest.fixture()
def folders(tmp_path: Path) -> tuple[Path, Path]:
    """Two frames of 5 cars at 10-50 m: boxes 1 cm off (right at 0.7) or 1.5 m off (wrong at 0.7, still
    overlapping their car), intervals of +-1 m around the estimate (hold for the first, miss for the
    second)."""
    root, pred = tmp_path / "data", tmp_path / "pred"
    for sub in ("label_2", "image_2"):
        (root / "training" / sub).mkdir(parents=True)
    (root / "ImageSets").mkdir()
    pred.mkdir()
    for f, dz in enumerate((0.01, 1.5)):
        fid = f"{f:06d}"
        cars = [_car(s, 10.0 + 10.0 * s) for s in range(5)]
        (root / "training" / "label_2" / f"{fid}.txt").write_text(format_labels(cars))
        records = [_record(c, 0.8, dz, [c.location[2] + dz - 1.0, c.location[2] + dz + 1.0]) for c in cars]
        (pred / f"{fid}.json").write_text(json.dumps({"frame_id": fid, "objects": records}))
    (root / "ImageSets" / "val.txt").write_text("000000\n000001\n")
    return root, pred


def test_trust_report_counts_right_boxes_and_intervals(folders) -> None:
    root, pred = folders
    report = trust_report(root, pred, "val")
    assert report["boxes"] == 10 and report["right"] == 5
    assert report["ece"] == pytest.approx(0.5)  # 10 bins of one box at 0.8: |0.8 - 1| or |0.8 - 0|
    cov = {b["bucket"]: b for b in report["depth_interval"]}
    assert cov["0-20 m"]["boxes"] == 2 and cov["0-20 m"]["coverage"] == 0.5
    assert cov["20-40 m"]["boxes"] == 4 and cov["40+ m"]["boxes"] == 4
    assert all(b["median_width_m"] == pytest.approx(2.0) for b in report["depth_interval"])


def test_evaluate_reliability_writes_the_diagram_and_its_figures(folders, tmp_path, capsys) -> None:
    root, pred = folders
    for f in ("000000", "000001"):
        records = json.loads((pred / f"{f}.json").read_text())["objects"]
        (pred / f"{f}.txt").write_text("".join(
            f"Car 0 0 -0.5 {' '.join(map(str, r['box_left']))} 1.5 1.6 4.0 {' '.join(map(str, r['location']))} 0.3 0.8\n"
            for r in records))
    png = tmp_path / "rel.png"
    assert main(["evaluate", "--gt", str(root), "--split", "val", "--pred", str(pred), "--reliability", str(png),
                 "--no-progress"]) == 0
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert json.loads(png.with_suffix(".json").read_text())["right"] == 5
    assert "ECE 0.500" in capsys.readouterr().out


def test_reliability_needs_the_json_records(folders) -> None:
    root, pred = folders
    (pred / "000001.json").unlink()
    assert main(["evaluate", "--gt", str(root), "--split", "val", "--pred", str(pred),
                 "--reliability", str(pred / "r.png"), "--no-progress"]) == 2
