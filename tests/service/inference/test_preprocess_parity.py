"""The service prepares network inputs exactly as the training/torch-predict code does.

``model.predict.preprocess`` (torch) is the reference: same resize, rounding, padding and values,
so a model is served on the pixels it was trained and scored on. (Test-only torch import; the
service package itself never imports torch.)
"""

from __future__ import annotations

import numpy as np
import pytest

from geometry.kitti.dataset import KittiFolder, read_rgb
from service.inference.input_policy import InputPolicy


@pytest.mark.parametrize("preset, reference_focal_px", [("tiny", None), ("lite", None), ("paper", None),
                                                        ("lite", 500.0)])
def test_input_tensors_match_model_predict(kitti_demo, preset, reference_focal_px) -> None:
    """Also for a policy that scales by the camera (a reference focal length)."""
    import dataclasses

    from model.config import get_preset
    from model.predict import preprocess

    cfg = dataclasses.replace(get_preset(preset), reference_focal_px=reference_focal_px)
    left = read_rgb(kitti_demo / "image_2" / "srcnn_demo.png")
    right = read_rgb(kitti_demo / "image_3" / "srcnn_demo.png")
    fx = KittiFolder(kitti_demo.parent, subset=kitti_demo.name).calib("srcnn_demo").stereo.fx
    ref_left, ref_right, (sx, sy) = preprocess(left, right, cfg, fx)
    policy = InputPolicy.from_metadata(cfg.input_policy).for_camera(fx)
    ours_left, ours_right = policy.to_tensor(left), policy.to_tensor(right)
    assert ours_left.shape == tuple(ref_left.shape)
    np.testing.assert_array_equal(ours_left, ref_left.numpy())
    np.testing.assert_array_equal(ours_right, ref_right.numpy())
    new_w, new_h = policy.resized_size(left.shape[1], left.shape[0])
    assert (new_w / left.shape[1], new_h / left.shape[0]) == pytest.approx((sx, sy), rel=1e-12)
