"""The per-request fast paths give the same pixels and tensors as the straightforward code.

- :func:`service.request.images.decode_rgb8` decodes straight to RGB; the reference is what the training
  and evaluation readers do (``IMREAD_UNCHANGED`` then :func:`geometry.kitti.dataset.to_rgb8`).
- :meth:`service.inference.input_policy.InputPolicy.to_tensor` against the plain formula (resize, zero canvas,
  per-channel copy, affine range), for policies the torch parity test does not cover (BGR,
  other value ranges, no resize, no padding).
"""

from __future__ import annotations

import io

import cv2
import numpy as np
import pytest
from PIL import Image

from geometry.kitti.dataset import to_rgb8
from service.inference.input_policy import InputPolicy
from service.request.images import decode_rgb8, read_header


def _texture(h: int = 37, w: int = 53) -> np.ndarray:
    rng = np.random.default_rng(0)
    return cv2.GaussianBlur(rng.integers(0, 256, (h, w, 3), dtype=np.uint8), (5, 5), 0)


def _pil_png(img: Image.Image, **kw) -> bytes:
    buf = io.BytesIO()
    img.save(buf, format="PNG", **kw)
    return buf.getvalue()


def _cases() -> dict[str, bytes]:
    base = _texture()
    wide = base.astype(np.uint16) * 257 + np.random.default_rng(1).integers(0, 200, base.shape).astype(np.uint16)
    pal = Image.fromarray(base).quantize(16)
    cmyk = io.BytesIO()
    Image.fromarray(base).convert("CMYK").save(cmyk, format="JPEG")
    enc = lambda ext, img, *p: cv2.imencode(ext, img, list(p))[1].tobytes()  # noqa: E731
    return {
        "png_rgb8": enc(".png", base),
        "png_gray8": enc(".png", base[:, :, 0]),
        "png_rgba8": enc(".png", np.dstack([base, base[:, :, :1]])),
        "png_rgb16": enc(".png", wide),
        "png_gray16": enc(".png", wide[:, :, 0]),
        "png_rgba16": enc(".png", np.dstack([wide, wide[:, :, :1]])),
        "png_palette": _pil_png(pal),
        "png_palette_trns": _pil_png(pal, transparency=3),
        "png_gray_alpha": _pil_png(Image.fromarray(np.dstack([base[:, :, 0], base[:, :, 1]]), mode="LA")),
        "png_1bit": _pil_png(Image.fromarray(base[:, :, 0] > 128)),
        "jpeg": enc(".jpg", base, cv2.IMWRITE_JPEG_QUALITY, 90),
        "jpeg_gray": enc(".jpg", base[:, :, 0]),
        "jpeg_progressive": enc(".jpg", base, cv2.IMWRITE_JPEG_PROGRESSIVE, 1),
        "jpeg_cmyk": cmyk.getvalue(),
    }


CASES = _cases()


@pytest.mark.parametrize("kind", sorted(CASES))
def test_decode_equals_the_readers_pixels(kind: str) -> None:
    data = CASES[kind]
    reference = to_rgb8(cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED))
    ours = decode_rgb8(data, read_header(data, "left"), "left")
    assert ours.dtype == np.uint8 and ours.shape == reference.shape == (37, 53, 3)
    np.testing.assert_array_equal(ours, reference)


def test_decode_ignores_exif_orientation() -> None:
    """A JPEG tagged "rotate 90" keeps its stored size and pixels: its calibration is for those."""
    base = _texture(40, 64)
    exif = Image.Exif()
    exif[0x0112] = 6  # Orientation: rotate 90 CW to display
    buf = io.BytesIO()
    Image.fromarray(base).save(buf, format="JPEG", exif=exif.tobytes(), quality=95)
    data = buf.getvalue()
    assert cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR).shape[:2] == (64, 40)  # the tag works
    ours = decode_rgb8(data, read_header(data, "left"), "left")
    reference = to_rgb8(cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED))
    assert ours.shape == (40, 64, 3)
    np.testing.assert_array_equal(ours, reference)


def _reference_tensor(policy: InputPolicy, rgb: np.ndarray) -> np.ndarray:
    """The plain formula: resize (INTER_LINEAR), zero canvas, channel copy, affine value range."""
    h, w = rgb.shape[:2]
    new_w, new_h = policy.resized_size(w, h)
    if (new_w, new_h) != (w, h):
        rgb = cv2.resize(rgb, (new_w, new_h), interpolation=cv2.INTER_LINEAR)
    pad_w, pad_h = policy.padded_size(new_w, new_h)
    out = np.zeros((1, 3, pad_h, pad_w), np.float32)
    chw = rgb.transpose(2, 0, 1).astype(np.float32)
    if policy.color == "BGR":
        chw = chw[::-1]
    lo, hi = policy.value_range
    out[0, :, :new_h, :new_w] = chw * np.float32((hi - lo) / 255.0) + np.float32(lo)
    return out


@pytest.mark.parametrize("policy", [
    InputPolicy(scale=0.6, pad_multiple=32),
    InputPolicy(scale=1.0, pad_multiple=32),
    InputPolicy(scale=1.0, pad_multiple=1),
    InputPolicy(short_side=64, max_side=100, pad_multiple=16, color="BGR"),
    InputPolicy(scale=0.5, pad_multiple=8, value_range=(0.0, 1.0)),
    InputPolicy(scale=0.75, pad_multiple=32, color="BGR", value_range=(-1.0, 1.0)),
], ids=["lite", "no-resize", "no-pad", "short-side-bgr", "unit-range", "signed-range"])
def test_network_input_equals_the_plain_formula(policy: InputPolicy) -> None:
    rgb = _texture(75, 123)
    ours = policy.to_tensor(rgb)
    reference = _reference_tensor(policy, rgb)
    assert ours.shape == reference.shape and ours.dtype == np.float32 and ours.flags.c_contiguous
    if policy.value_range == (0.0, 255.0):
        np.testing.assert_array_equal(ours, reference)  # integers in float32: exact
    else:
        np.testing.assert_allclose(ours, reference, rtol=0, atol=1e-6)
    new_w, new_h = policy.resized_size(123, 75)
    assert not ours[0, :, new_h:, :].any() and not ours[0, :, :, new_w:].any()  # the padding is zero
