"""The one prediction writer (``geometry.kitti.predictions``) and the one frame selection
(``geometry.kitti.dataset.select_frames``) that every ``predict`` path, ``diagnose`` and
``fit-confidence`` use."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from geometry.kitti.dataset import DatasetError, KittiFolder, select_frames
from geometry.kitti.predictions import write_prediction


def _folder(root: Path, ids: list[str]) -> KittiFolder:
    (root / "training" / "image_2").mkdir(parents=True)
    for fid in ids:
        cv2.imwrite(str(root / "training" / "image_2" / f"{fid}.png"), np.zeros((4, 4, 3), np.uint8))
    (root / "ImageSets").mkdir()
    (root / "ImageSets" / "val.txt").write_text("".join(f"{i}\n" for i in ids[1:]))
    (root / "ImageSets" / "none.txt").write_text("")
    return KittiFolder(root)


def test_select_frames_takes_the_first_limit_of_the_split(tmp_path: Path) -> None:
    folder = _folder(tmp_path, ["000000", "000001", "000002", "000003"])
    assert select_frames(folder, "val") == ["000001", "000002", "000003"]
    assert select_frames(folder, "val", 2) == ["000001", "000002"]
    assert select_frames(folder, None, 10) == ["000000", "000001", "000002", "000003"]
    with pytest.raises(DatasetError, match="--limit must be >= 1, got 0"):
        select_frames(folder, "val", 0)
    with pytest.raises(DatasetError, match="split 'none' of .* has no frames"):
        select_frames(folder, "none")


def test_write_prediction_writes_both_files_atomically(tmp_path: Path) -> None:
    doc = {"objects": [{"score": 0.5}], "image": {"width": 4, "height": 4}}
    write_prediction(tmp_path, "000007", "Car 0 0 0\n", doc)
    write_prediction(tmp_path, "000007", "", {"objects": []})  # replaced, not appended
    assert sorted(p.name for p in tmp_path.iterdir()) == ["000007.json", "000007.txt"]  # no temporary left
    assert (tmp_path / "000007.txt").read_text() == ""
    text = (tmp_path / "000007.json").read_text()
    assert text == json.dumps({"frame_id": "000007", "objects": []}, indent=1)
    write_prediction(tmp_path, "000008", "", doc)
    assert list(json.loads((tmp_path / "000008.json").read_text())) == ["frame_id", "objects", "image"]
