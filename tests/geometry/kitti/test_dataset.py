"""KittiFolder: reading a KITTI-layout folder (the real demo frame's layout, and a written one)."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from geometry.calib import KittiCalib
from geometry.kitti.dataset import DatasetError, KittiFolder, read_rgb, to_rgb8
from geometry.errors import GeometryError
from geometry.kitti.labels import KittiObject, write_labels
from tests.support import TEST_DATA


def _make(root: Path, ids: list[str], labels: bool = True) -> None:
    t = root / "training"
    for sub in ("image_2", "image_3", "calib") + (("label_2",) if labels else ()):
        (t / sub).mkdir(parents=True)
    calib = (TEST_DATA / "kitti_demo" / "calib" / "srcnn_demo.txt").read_text()
    for i, fid in enumerate(ids):
        img = np.zeros((20, 30, 3), np.uint8)
        img[..., 0] = i  # B channel in OpenCV's order
        img[0, 0] = (10, 20, 30)
        cv2.imwrite(str(t / "image_2" / f"{fid}.png"), img)
        cv2.imwrite(str(t / "image_3" / f"{fid}.png"), img[:, ::-1])
        (t / "calib" / f"{fid}.txt").write_text(calib)
        if labels:
            write_labels(t / "label_2" / f"{fid}.txt", [KittiObject(
                "Car", 0.0, 0, 0.1, (1.0, 2.0, 10.0, 12.0), (1.5, 1.6, 3.9), (1.0, 1.65, 20.0), 0.15)])
    (root / "ImageSets").mkdir()
    (root / "ImageSets" / "val.txt").write_text("\n".join(ids[1:]) + "\n\n")


def test_reads_frames_splits_and_labels(tmp_path: Path) -> None:
    _make(tmp_path, ["000000", "000003", "000007"])
    kf = KittiFolder(tmp_path)
    assert kf.split_ids() == kf.split_ids("all") == ["000000", "000003", "000007"]
    assert kf.split_ids("val") == ["000003", "000007"]
    lst = tmp_path / "mine.txt"
    lst.write_text("000007\n")
    assert kf.split_ids(lst) == ["000007"]
    left = kf.read_left("000003")
    assert left.shape == (20, 30, 3) and left.dtype == np.uint8
    assert tuple(left[0, 0]) == (30, 20, 10) and left[5, 5, 2] == 1  # RGB
    np.testing.assert_array_equal(kf.read_right("000003"), left[:, ::-1])
    assert isinstance(kf.calib("000000"), KittiCalib)
    assert kf.has_labels() and kf.labels("000007")[0].type == "Car"


def test_imagesets_name_wins_over_a_file_in_the_working_directory(tmp_path: Path, monkeypatch) -> None:
    _make(tmp_path / "d", ["000000", "000001"])
    monkeypatch.chdir(tmp_path)
    Path("val").write_text("999999\n")
    assert KittiFolder(tmp_path / "d").split_ids("val") == ["000001"]
    assert KittiFolder(tmp_path / "d").split_ids(Path("val")) == ["999999"]


def test_missing_parts_raise_dataset_errors(tmp_path: Path) -> None:
    with pytest.raises(DatasetError, match="not a KITTI-layout folder"):
        KittiFolder(tmp_path)
    _make(tmp_path, ["000000"], labels=False)
    kf = KittiFolder(tmp_path)
    assert not kf.has_labels()
    with pytest.raises(DatasetError, match="000009"):
        kf.read_left("000009")
    with pytest.raises(DatasetError, match="missing file"):
        kf.labels("000000")
    with pytest.raises(DatasetError, match="split 'test'"):
        kf.split_ids("test")
    bad = tmp_path / "training" / "image_2" / "000000.png"
    bad.write_bytes(b"not a png")
    with pytest.raises(DatasetError, match="cannot decode"):
        read_rgb(bad)
    assert issubclass(DatasetError, GeometryError)


def test_real_demo_folder_layout(kitti_demo: Path) -> None:
    # the demo frame uses KITTI's sub-folders without the training/ level
    kf = KittiFolder(kitti_demo.parent, subset=kitti_demo.name)
    assert kf.split_ids() == ["srcnn_demo"]
    left, right = kf.read_left("srcnn_demo"), kf.read_right("srcnn_demo")
    assert left.shape == right.shape and left.shape[2] == 3 and left.shape[1] > 1200
    assert kf.calib("srcnn_demo").stereo.baseline_m == pytest.approx(0.5327, abs=1e-4)


def test_to_rgb8_conversions() -> None:
    gray = np.arange(6, dtype=np.uint8).reshape(2, 3)
    assert to_rgb8(gray).shape == (2, 3, 3) and (to_rgb8(gray)[..., 1] == gray).all()
    bgra = np.zeros((2, 2, 4), np.uint8)
    bgra[..., 0] = 200
    assert tuple(to_rgb8(bgra)[0, 0]) == (0, 0, 200)
    deep = np.full((2, 2, 3), 65535, np.uint16)
    assert to_rgb8(deep).dtype == np.uint8 and to_rgb8(deep).max() == 255
    with pytest.raises(DatasetError):
        to_rgb8(np.zeros((2, 2, 3), np.float32))
