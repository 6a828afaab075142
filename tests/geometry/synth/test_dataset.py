"""Synthetic datasets on disk: KITTI layout, deterministic bytes, refusals, the train/val split."""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np
import pytest

from geometry.kitti.dataset import KittiFolder
from geometry.kitti.labels import read_labels
from geometry.synth.dataset import generate_dataset, split_ids
from geometry.synth.render import render_frame
from geometry.synth.settings import SynthError, SynthSettings

HALF = SynthSettings(image_scale=0.5)


def _digest(root: Path) -> dict[str, str]:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


def test_generate_dataset_layout_and_round_trip(tmp_path: Path) -> None:
    record = generate_dataset(tmp_path / "d", 6, seed=3, val_fraction=0.5, progress=False, settings=HALF)
    kf = KittiFolder(tmp_path / "d")
    train, val = kf.split_ids("train"), kf.split_ids("val")
    assert sorted(train + val) == [f"{i:06d}" for i in range(6)] and len(val) == 3
    assert record["seed"] == 3 and record["settings"]["image_scale"] == 0.5 and record["complete"]
    assert record["stats"]["Car"] == sum(lab.type == "Car" for i in range(6) for lab in kf.labels(f"{i:06d}"))
    for i in range(6):
        fid = f"{i:06d}"
        frame = render_frame(np.random.default_rng([3, i]), HALF)
        assert kf.labels(fid) == frame.labels
        np.testing.assert_array_equal(kf.read_left(fid), frame.left)
        np.testing.assert_array_equal(kf.read_right(fid), frame.right)
        calib = kf.calib(fid)
        np.testing.assert_allclose(calib.P2, HALF.P2, rtol=1e-12)
        np.testing.assert_array_equal(calib.R0_rect, np.eye(3))
        assert calib.Tr_velo_to_cam is not None and calib.stereo.baseline_m == pytest.approx(0.5327, abs=1e-4)
    assert (tmp_path / "d" / "synth.json").is_file()


def test_same_seed_gives_identical_bytes(tmp_path: Path) -> None:
    s = SynthSettings(image_scale=0.25)
    generate_dataset(tmp_path / "a", 4, seed=11, progress=False, settings=s)
    generate_dataset(tmp_path / "b", 4, seed=11, progress=False, settings=s)
    generate_dataset(tmp_path / "c", 4, seed=12, progress=False, settings=s)
    a, b, c = _digest(tmp_path / "a"), _digest(tmp_path / "b"), _digest(tmp_path / "c")
    assert len(a) == 4 * 4 + 3 and a == b
    assert a["training/image_2/000000.png"] != c["training/image_2/000000.png"]
    # a frame does not depend on how many frames are drawn
    generate_dataset(tmp_path / "e", 2, seed=11, progress=False, settings=s)
    e = _digest(tmp_path / "e")
    assert e["training/image_3/000001.png"] == a["training/image_3/000001.png"]


def test_worker_processes_write_the_same_bytes(tmp_path: Path) -> None:
    """Frame i is drawn from (seed, i) alone, so frames rendered by worker processes are the
    single-process files byte for byte, record included."""
    s = SynthSettings(image_scale=0.25)
    one = generate_dataset(tmp_path / "one", 5, seed=4, progress=False, settings=s)
    two = generate_dataset(tmp_path / "two", 5, seed=4, progress=False, settings=s, workers=2)
    a, b = _digest(tmp_path / "one"), _digest(tmp_path / "two")
    assert len(a) == 5 * 4 + 3 and a == b  # synth.json too: how it was rendered is not part of the data
    assert one == two
    with pytest.raises(SynthError, match="workers"):
        generate_dataset(tmp_path / "x", 2, progress=False, settings=s, workers=0)


def test_generate_dataset_refuses_bad_input(tmp_path: Path) -> None:
    with pytest.raises(SynthError, match="count"):
        generate_dataset(tmp_path / "x", 0, progress=False)
    with pytest.raises(SynthError, match="val_fraction"):
        generate_dataset(tmp_path / "x", 2, val_fraction=1.5, progress=False)
    other = tmp_path / "other"
    other.mkdir()
    (other / "notes.txt").write_text("keep me")
    with pytest.raises(SynthError, match="not empty"):
        generate_dataset(other, 1, progress=False, settings=HALF, overwrite=True)
    assert (other / "notes.txt").read_text() == "keep me"
    s = SynthSettings(image_scale=0.2)
    generate_dataset(tmp_path / "d", 3, progress=False, settings=s)
    with pytest.raises(SynthError, match="not empty"):
        generate_dataset(tmp_path / "d", 2, progress=False, settings=s)
    generate_dataset(tmp_path / "d", 2, progress=False, settings=s, overwrite=True)
    assert sorted(p.name for p in (tmp_path / "d" / "training" / "image_2").iterdir()) == ["000000.png", "000001.png"]
    with pytest.raises(SynthError):
        SynthSettings(image_scale=0.0)


def test_split_ids() -> None:
    train, val = split_ids(10, 0, 0.3)
    assert len(val) == 3 and not set(train) & set(val) and len(train) + len(val) == 10
    assert split_ids(2, 0, 0.01)[1] and split_ids(2, 0, 0.99)[0]
    assert split_ids(5, 0, 0.0)[1] == [] and split_ids(5, 0, 1.0)[0] == []
    assert split_ids(10, 0, 0.3) == split_ids(10, 0, 0.3) != split_ids(10, 1, 0.3)


def test_written_labels_read_back(tmp_path: Path) -> None:
    generate_dataset(tmp_path / "d", 2, seed=1, progress=False, settings=HALF)
    text = (tmp_path / "d" / "training" / "label_2" / "000000.txt").read_text()
    for line in text.splitlines():
        fields = line.split()
        assert len(fields) == 15
        if fields[0] == "DontCare":
            assert fields[1:4] == ["-1", "-1", "-10"] and fields[-4:] == ["-1000", "-1000", "-1000", "-10"]
    assert read_labels(tmp_path / "d" / "training" / "label_2" / "000000.txt") == \
        render_frame(np.random.default_rng([1, 0]), HALF).labels
