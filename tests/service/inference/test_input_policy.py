"""The network's input policy (model metadata -> resize, padding, colour order, value range)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from service.inference.backends.base import ModelError
from service.inference.input_policy import InputPolicy


def test_policy_fixed_scale_and_padding() -> None:
    p = InputPolicy(scale=0.6, pad_multiple=32)
    assert p.resized_size(1242, 375) == (745, 225)
    assert p.padded_size(745, 225) == (768, 256)


def test_policy_short_side_with_cap() -> None:
    p = InputPolicy(short_side=600, max_side=1000, pad_multiple=32)
    assert p.resize_factor(1242, 375) == pytest.approx(1000 / 1242)  # capped by the long side
    assert InputPolicy(short_side=600).resize_factor(800, 400) == pytest.approx(1.5)
    assert InputPolicy().resize_factor(640, 480) == 1.0


def test_policy_tensor_layout_colour_and_range() -> None:
    rng = np.random.default_rng(0)
    img = rng.integers(0, 256, (37, 53, 3), dtype=np.uint8)
    t = InputPolicy(scale=1.0, pad_multiple=32).to_tensor(img)
    assert t.shape == (1, 3, 64, 64) and t.dtype == np.float32
    np.testing.assert_array_equal(t[0, :, :37, :53], np.moveaxis(img, 2, 0).astype(np.float32))
    assert not t[0, :, 37:].any() and not t[0, :, :, 53:].any()  # zero padding bottom/right
    bgr01 = InputPolicy(scale=1.0, pad_multiple=1, color="BGR", value_range=(0.0, 1.0)).to_tensor(img)
    np.testing.assert_allclose(bgr01[0], np.moveaxis(img[:, :, ::-1], 2, 0) / 255.0, rtol=1e-6)


def test_policy_resize_matches_opencv_linear() -> None:
    img = np.random.default_rng(1).integers(0, 256, (100, 160, 3), dtype=np.uint8)
    t = InputPolicy(scale=0.5, pad_multiple=1).to_tensor(img)
    ref = cv2.resize(img, (80, 50), interpolation=cv2.INTER_LINEAR)
    np.testing.assert_array_equal(t[0], np.moveaxis(ref, 2, 0).astype(np.float32))


@pytest.mark.parametrize("meta", [{"scale": -1}, {"scale": "x"}, {"color": "HSV"}, {"pad_multiple": 0},
                                  {"range": [0]}])
def test_policy_metadata_errors(meta) -> None:
    with pytest.raises(ModelError):
        InputPolicy.from_metadata({"scale": 0.5, "pad_multiple": 32, **meta})
