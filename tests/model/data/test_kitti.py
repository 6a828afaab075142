"""model.data.kitti.StereoKittiDataset: the order of the training pipeline (flip at the original size,
then resize, then scale the targets), frames without a usable object dropped in training only, and
the flips drawn per (seed, epoch, index)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch

from geometry.kitti.dataset import DatasetError
from model.config import get_preset, replace
from model.data.kitti import StereoKittiDataset
from geometry.synth.dataset import generate_dataset
from geometry.synth.settings import SynthSettings

FRAMES = 8


@pytest.fixture(scope="module")
def synth(tmp_path_factory):
    root = tmp_path_factory.mktemp("pipeline") / "synth"
    generate_dataset(root, FRAMES, seed=11, val_fraction=0.0, progress=False,
                     settings=SynthSettings(image_scale=0.5, max_objects=6, van_probability=0.0))
    return root


def _flips(ds: StereoKittiDataset) -> list[bool]:
    return [bool(ds[i]["flipped"]) for i in range(len(ds))]


def _resized(img: np.ndarray, size: tuple[int, int]) -> torch.Tensor:
    out = cv2.resize(np.ascontiguousarray(img), size, interpolation=cv2.INTER_LINEAR)
    return torch.from_numpy(out.transpose(2, 0, 1).copy()).float()


def test_flip_happens_at_the_original_size_then_resize_then_target_scaling(synth):
    cfg = replace(get_preset("tiny"), flip=True)  # input_scale 0.5: the network sees half size
    ds = StereoKittiDataset(synth, "all", cfg, seed=3)
    seen = set()
    for i in range(len(ds)):
        raw, out = ds.raw_sample(i), ds[i]
        height, width = raw["left"].shape[:2]
        sx, sy = out["scale"]
        new_w, new_h = int(out["left"].shape[2]), int(out["left"].shape[1])
        assert out["image_size"] == (width, height)
        assert (new_w, new_h) == (round(width * 0.5), round(height * 0.5))
        assert (sx, sy) == (new_w / width, new_h / height)
        rt, t = raw["targets"], out["targets"]
        if out["flipped"]:
            # the new left view is the mirrored old right one, mirrored about the ORIGINAL width
            b, pb = rt["boxes_right"], rt["projected_right"]
            expected = np.stack([(width - 1 - b[:, 2]) * sx, b[:, 1] * sy, (width - 1 - b[:, 0]) * sx, b[:, 3] * sy], 1)
            expected_projected = np.stack([(width - 1 - pb[:, 2]) * sx, pb[:, 1] * sy, (width - 1 - pb[:, 0]) * sx,
                                           pb[:, 3] * sy], 1)
            image = _resized(raw["right"][:, ::-1], (new_w, new_h))
            expected_u = ((width - 1) - rt["keypoint_u_right"]) * sx
            valid = rt["keypoint_corner_right"] >= 0
        else:
            expected = rt["boxes_left"] * np.array([sx, sy, sx, sy])
            expected_projected = rt["projected_left"] * np.array([sx, sy, sx, sy])
            image = _resized(raw["left"], (new_w, new_h))
            expected_u = rt["keypoint_u"] * sx
            valid = rt["keypoint_corner"] >= 0
        np.testing.assert_allclose(t["boxes_left"].numpy(), expected, rtol=0, atol=1e-3)
        np.testing.assert_allclose(t["projected_left"].numpy(), expected_projected, rtol=0, atol=1e-3)
        np.testing.assert_allclose(t["keypoint_u"].numpy()[valid], expected_u[valid], rtol=0, atol=1e-3)
        torch.testing.assert_close(out["left"], image, rtol=0, atol=0)
        # the metric targets are not pixel quantities: untouched by the resize
        np.testing.assert_array_equal(t["dimensions"].numpy(), rt["dimensions"])
        seen.add(bool(out["flipped"]))
    assert seen == {True, False}, "the seed must give both flipped and unflipped frames"


def test_frames_without_a_usable_object_are_dropped_in_training_only(synth, tmp_path):
    import shutil

    root = tmp_path / "copy"
    shutil.copytree(synth, root)
    cfg = get_preset("tiny")
    label_dir = root / "training" / "label_2"
    ids = sorted(p.stem for p in label_dir.glob("*.txt"))
    usable = StereoKittiDataset(root, "all", cfg).frame_ids
    assert len(usable) >= 4, usable
    # of frames that had usable cars: one left without any object, one with DontCare only, one whose
    # only car is shorter than the preset's minimum box height
    emptied = usable[:3]
    (label_dir / f"{emptied[0]}.txt").write_text("")
    (label_dir / f"{emptied[1]}.txt").write_text(
        "DontCare -1 -1 -10 100.00 100.00 200.00 150.00 -1 -1 -1 -1000 -1000 -1000 -10\n")
    (label_dir / f"{emptied[2]}.txt").write_text(
        "Car 0.00 0 0.00 100.00 100.00 130.00 104.00 1.50 1.60 3.90 0.00 1.60 60.00 0.00\n")
    assert StereoKittiDataset(root, "all", cfg).frame_ids == [f for f in usable if f not in emptied]
    assert StereoKittiDataset(root, "all", cfg, train=False).frame_ids == ids
    labels = [label_dir / f"{f}.txt" for f in ids]
    for p in labels:
        p.write_text("")
    with pytest.raises(DatasetError, match="no frame with a usable"):
        StereoKittiDataset(root, "all", cfg)


def test_flips_are_drawn_per_seed_epoch_and_index(synth):
    cfg = replace(get_preset("tiny"), flip=True)
    ds = StereoKittiDataset(synth, "all", cfg, seed=5)
    epoch0 = _flips(ds)
    # the same draw whatever the access order or the process (a fresh object, as in a worker)
    again = StereoKittiDataset(synth, "all", cfg, seed=5)
    assert [bool(again[i]["flipped"]) for i in reversed(range(len(again)))][::-1] == epoch0
    ds.set_epoch(1)
    epoch1 = _flips(ds)
    ds.set_epoch(0)
    assert _flips(ds) == epoch0
    # each is the documented generator's draw, so epochs and seeds differ
    assert epoch0 == [np.random.default_rng([5, 0, i]).random() < 0.5 for i in range(len(ds))]
    assert epoch1 == [np.random.default_rng([5, 1, i]).random() < 0.5 for i in range(len(ds))]
    assert epoch0 != epoch1
    assert _flips(StereoKittiDataset(synth, "all", cfg, seed=6)) != epoch0
    # flip off in the preset, or not training: never flipped
    assert not any(_flips(StereoKittiDataset(synth, "all", replace(cfg, flip=False), seed=5)))
    assert not any(_flips(StereoKittiDataset(synth, "all", cfg, seed=5, train=False)))
