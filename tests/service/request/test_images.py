"""The uploaded images: the header walk and its limits, the decoders, and the answer to every bad image
(400 undecodable, 413 over a size or work limit before decoding, 422 a pair the network cannot take)."""

from __future__ import annotations

import os
import struct
import subprocess
import sys
import zlib

import cv2
import numpy as np
import pytest
from tests.support import REPO
from tests.support.error_responses import assert_error, assert_still_healthy, post_detect
from tests.support.service import app_client, encode_jpeg, encode_png

from service.errors import ServiceError
from service.request.images import ImageHeader, check_limits, decode_bytes, decode_pair, decode_rgb8, read_header


def _png_with_size(width: int, height: int) -> bytes:
    """A valid-looking PNG whose IHDR claims width x height but whose data is one tiny row."""
    def chunk(kind: bytes, payload: bytes) -> bytes:
        return struct.pack(">I", len(payload)) + kind + payload + struct.pack(">I", zlib.crc32(kind + payload))
    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(b"\x00" * 16))
            + chunk(b"IEND", b""))


def _jpeg_with_size(jpeg: bytes, width: int, height: int) -> bytes:
    """Rewrite the SOF0 frame size of a real JPEG."""
    i = jpeg.index(b"\xff\xc0")
    return jpeg[:i + 5] + struct.pack(">HH", height, width) + jpeg[i + 9:]


def _segment(marker: int, payload: bytes) -> bytes:
    return bytes([0xFF, marker]) + struct.pack(">H", len(payload) + 2) + payload


def _sof(width: int, height: int) -> bytes:
    return _segment(0xC0, struct.pack(">BHHB", 8, height, width, 3) + b"\x01\x22\x00\x02\x11\x01\x03\x11\x01")


def _scans(jpeg: bytes) -> list[int]:
    return [i for i in range(len(jpeg) - 1) if jpeg[i] == 0xFF and jpeg[i + 1] == 0xDA]


def _many_scans(jpeg: bytes, extra: int) -> bytes:
    """A progressive JPEG with its last scan repeated ``extra`` times (libjpeg decodes it all)."""
    last = _scans(jpeg)[-1]
    return jpeg[:-2] + jpeg[last:-2] * extra + b"\xff\xd9"


# --- the header walk and the decoder (units) --------------------------------------------------

@pytest.mark.parametrize("kind", ["png8", "png16", "gray", "rgba", "jpeg", "jpeg_gray", "jpeg_progressive"])
def test_header_agrees_with_the_decoder(kind) -> None:
    rng = np.random.default_rng(2)
    img = rng.integers(0, 256, (45, 70, 3), dtype=np.uint8)
    if kind == "png8":
        data, depth, ch = cv2.imencode(".png", img)[1].tobytes(), 8, 3
    elif kind == "png16":
        data, depth, ch = cv2.imencode(".png", img.astype(np.uint16) * 257)[1].tobytes(), 16, 3
    elif kind == "gray":
        data, depth, ch = cv2.imencode(".png", img[:, :, 0])[1].tobytes(), 8, 1
    elif kind == "rgba":
        data, depth, ch = cv2.imencode(".png", np.dstack([img, img[:, :, :1]]))[1].tobytes(), 8, 4
    elif kind == "jpeg":
        data, depth, ch = cv2.imencode(".jpg", img)[1].tobytes(), 8, 3
    elif kind == "jpeg_gray":
        data, depth, ch = cv2.imencode(".jpg", img[:, :, 0])[1].tobytes(), 8, 1
    else:
        data = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_PROGRESSIVE, 1])[1].tobytes()
        depth, ch = 8, 3
    h = read_header(data, "left")
    assert (h.width, h.height, h.bit_depth, h.channels) == (70, 45, depth, ch)
    rgb = decode_rgb8(data, h, "left")
    assert rgb.shape == (45, 70, 3) and rgb.dtype == np.uint8
    if kind in ("png8", "png16"):
        np.testing.assert_array_equal(rgb, img[:, :, ::-1])  # BGR file -> RGB, 16 bit scaled back


def test_header_rejects_non_images_and_limits() -> None:
    with pytest.raises(ServiceError) as e:
        read_header(b"GIF89a....", "left")
    assert e.value.status == 400 and e.value.field == "left"
    with pytest.raises(ServiceError) as e:
        read_header(b"\xff\xd8\xff\xd9", "right")  # JPEG with no frame header
    assert e.value.status == 400 and e.value.field == "right"
    h = read_header(cv2.imencode(".png", np.zeros((10, 20, 3), np.uint8))[1].tobytes(), "left")
    check_limits(h, "left", max_pixels=200, max_side=20)
    with pytest.raises(ServiceError) as e:
        check_limits(h, "left", max_pixels=199, max_side=20)
    assert e.value.status == 413
    with pytest.raises(ServiceError):
        check_limits(h, "left", max_pixels=200, max_side=19)


def test_decode_pair_reports_the_bad_side() -> None:
    good = cv2.imencode(".png", np.zeros((10, 20, 3), np.uint8))[1].tobytes()
    hg = read_header(good, "left")
    with pytest.raises(ServiceError) as e:
        decode_pair(good, hg, good[:40], hg)
    assert e.value.field == "right"


def test_decode_budget_counts_bit_depth_and_channels() -> None:
    h8 = ImageHeader("png", 100, 50, 8, 3)
    h16 = ImageHeader("png", 100, 50, 16, 3)
    ga = ImageHeader("png", 100, 50, 8, 2)  # gray + alpha decodes as BGRA
    assert decode_bytes(h16) > 2 * decode_bytes(h8) - 100 * 50 * 3
    assert decode_bytes(ga) == 100 * 50 * 4 + 100 * 50 * 3


def test_the_decoder_itself_refuses_pixels_over_the_limit(tmp_path) -> None:
    """Whatever the walk says: in a process where the service set the limits before cv2 loaded,
    libjpeg's and libpng's own headers are checked against them before any pixel is allocated."""
    big = np.zeros((300, 400, 3), np.uint8)
    (tmp_path / "big.jpg").write_bytes(cv2.imencode(".jpg", big)[1].tobytes())
    (tmp_path / "big.png").write_bytes(cv2.imencode(".png", big)[1].tobytes())
    code = f"""
import sys
import service  # sets OPENCV_IO_MAX_IMAGE_* before cv2 is imported
from service.request import decoder_env
from service.errors import ServiceError
from service.request.images import ImageHeader, decode_rgb8
assert decoder_env.applied_limits() == (50000, 1000), decoder_env.applied_limits()
for name, fmt in (("big.jpg", "jpeg"), ("big.png", "png")):
    data = open(r"{tmp_path}/" + name, "rb").read()
    lie = ImageHeader(fmt, 100, 100, 8, 3)  # a walk fooled into a small size
    try:
        decode_rgb8(data, lie, "left")
    except ServiceError as exc:
        print(name, exc.status, exc.message)
    else:
        print(name, "decoded")
"""
    env = {**os.environ, "STEREO_RCNN_MAX_PIXELS": "50000", "STEREO_RCNN_MAX_SIDE": "1000",
           "PYTHONPATH": str(REPO), "OMP_NUM_THREADS": "1"}
    for k in ("OPENCV_IO_MAX_IMAGE_PIXELS", "OPENCV_IO_MAX_IMAGE_WIDTH", "OPENCV_IO_MAX_IMAGE_HEIGHT"):
        env.pop(k, None)
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    lines = out.stdout.strip().splitlines()
    assert lines == [l for l in lines if " 413 " in l] and len(lines) == 2, out.stdout


# --- undecodable images: 400 ------------------------------------------------------------------

def test_not_an_image(client, scene) -> None:
    assert_error(post_detect(client, scene, left=b"this is not an image at all"), 400, "invalid_image", "left")
    assert_still_healthy(client, scene)


def test_truncated_png(client, scene, capfd) -> None:
    data = scene["right_png"]
    for cut in (len(data) // 2, len(data) - 12):  # inside the image data; only IEND missing
        assert_error(post_detect(client, scene, right=data[:cut]), 400, "invalid_image", "right")
        assert "truncated PNG" in post_detect(client, scene, right=data[:cut]).json()["error"]["message"]
    # refused by the structure walk, before the decoder (whose libpng writes plain text to stderr)
    assert "libpng" not in capfd.readouterr().err
    assert_still_healthy(client, scene)


def test_truncated_jpeg(client, scene) -> None:
    data = encode_jpeg(scene["left"])
    assert_error(post_detect(client, scene, left=data[: len(data) // 2], right=encode_jpeg(scene["right"])),
                  400, "invalid_image", "left")


def test_png_signature_only(client, scene) -> None:
    assert_error(post_detect(client, scene, left=b"\x89PNG\r\n\x1a\n"), 400, "invalid_image", "left")


def test_empty_file(client, scene) -> None:
    assert_error(post_detect(client, scene, left=b""), 400, "empty_file", "left")
    assert_still_healthy(client, scene)


def test_a_second_frame_header_is_refused(client, scene) -> None:
    """A frame header hidden after the first (before or after the scan): refused, not decoded."""
    jpeg = encode_jpeg(scene["left"])
    first_scan = _scans(jpeg)[0]
    for at in (2, first_scan):  # right after SOI (ahead of the real one) or before the scan
        bad = jpeg[:at] + _sof(16000, 8000) + jpeg[at:]
        err = assert_error(post_detect(client, scene, left=bad, right=encode_jpeg(scene["right"])), 400, field="left")
        assert "frame header" in err["message"]
    # a frame header inside an APP segment's payload is data, not a marker: the walk and libjpeg agree
    hidden = jpeg[:2] + _segment(0xE1, _sof(16000, 8000)) + jpeg[2:]
    assert read_header(hidden, "left").width == scene["left"].shape[1]


@pytest.mark.parametrize("code", [0x00, 0xC8, 0xF0, 0x02])
def test_a_segment_the_decoder_would_not_skip_is_refused(client, scene, code) -> None:
    """FF00 outside a scan is a stuffed byte to libjpeg, which scans on and would find a frame header
    hidden in the "segment" a length-trusting walk skips; reserved codes are refused the same way."""
    jpeg = encode_jpeg(scene["left"])
    bad = jpeg[:2] + _segment(code, _sof(16000, 8000) + b"\x00" * 8) + jpeg[2:]
    err = assert_error(post_detect(client, scene, left=bad, right=encode_jpeg(scene["right"])), 400, field="left")
    assert "unexpected marker" in err["message"]


def test_multi_image_and_hierarchical_jpeg_and_animated_png_are_refused(client, scene) -> None:
    jpeg = encode_jpeg(scene["left"])
    right = encode_jpeg(scene["right"])
    mpo = jpeg + jpeg  # a second image after EOI, as in multi-picture (MPO) files
    err = assert_error(post_detect(client, scene, left=mpo, right=right), 400, field="left")
    assert "second image" in err["message"]
    dhp = jpeg[:2] + _segment(0xDE, b"\x08" + b"\x00" * 8) + jpeg[2:]
    err = assert_error(post_detect(client, scene, left=dhp, right=right), 400, field="left")
    assert "hierarchical" in err["message"]
    png = scene["left_png"]
    actl = struct.pack(">I", 8) + b"acTL" + struct.pack(">II", 2, 0)
    apng = png[:33] + actl + struct.pack(">I", zlib.crc32(actl[4:])) + png[33:]
    assert "animated" in assert_error(post_detect(client, scene, left=apng), 400, field="left")["message"]
    no_eoi = jpeg[:-2]
    assert_error(post_detect(client, scene, left=no_eoi, right=right), 400, field="left")
    assert client.get("/healthz").status_code == 200


# --- sizes: 413 before decoding, 422 for a pair the network cannot take -----------------------

def test_pixel_limit_from_png_header_before_decoding(client, scene) -> None:
    """A 60000 x 60000 PNG of a few dozen bytes (a decompression bomb) is refused from its IHDR."""
    bomb = _png_with_size(2000, 1500)  # 3e6 px > the fixture's 4e5 limit, side under the 2048 limit
    assert len(bomb) < 200
    err = assert_error(post_detect(client, scene, left=bomb, right=bomb), 413, "payload_too_large", "left")
    assert "pixels" in err["message"]
    err = assert_error(post_detect(client, scene, left=_png_with_size(60000, 10)), 413, "payload_too_large", "left")
    assert "side" in err["message"]
    assert_still_healthy(client, scene)


def test_pixel_limit_from_jpeg_header(client, scene) -> None:
    big = _jpeg_with_size(encode_jpeg(scene["left"]), 1000, 1000)
    assert_error(post_detect(client, scene, left=encode_jpeg(scene["left"]), right=big), 413, "payload_too_large",
                  "right")


def test_jpeg_scan_count_and_scan_work_are_bounded(contract_model, scene) -> None:
    prog = cv2.imencode(".jpg", scene["left"][:, :, ::-1].copy(), [cv2.IMWRITE_JPEG_PROGRESSIVE, 1])[1].tobytes()
    prog_r = cv2.imencode(".jpg", scene["right"][:, :, ::-1].copy(), [cv2.IMWRITE_JPEG_PROGRESSIVE, 1])[1].tobytes()
    n = read_header(prog, "left").scans
    assert n > 1
    with app_client(contract_model, max_jpeg_scans=n + 5) as c:
        assert post_detect(c, scene, left=_many_scans(prog, 5), right=prog_r).status_code == 200
        err = assert_error(post_detect(c, scene, left=_many_scans(prog, 6), right=prog_r), 413, field="left")
        assert "scans" in err["message"]
    pixels = scene["left"].shape[0] * scene["left"].shape[1]
    with app_client(contract_model, max_scan_pixels=pixels * (n + 1)) as c:  # work = scans x pixels
        assert post_detect(c, scene, left=_many_scans(prog, 1), right=prog_r).status_code == 200
        err = assert_error(post_detect(c, scene, left=_many_scans(prog, 2), right=prog_r), 413, field="left")
        assert "decode work" in err["message"]


def test_memory_budget_is_a_413_before_decoding(contract_model, scene) -> None:
    with app_client(contract_model, max_request_bytes=64 * 2**20) as c:
        assert post_detect(c, scene).status_code == 200
    with app_client(contract_model, max_request_bytes=4 * 2**20) as c:
        err = assert_error(post_detect(c, scene), 413)
        assert "memory budget" in err["message"]
        sixteen = encode_png(scene["left"].astype(np.uint16) * 257)
        assert assert_error(post_detect(c, scene, left=sixteen, right=sixteen), 413)


def test_left_and_right_of_different_sizes(client, scene) -> None:
    smaller = encode_png(scene["right"][:-8, :-16])
    assert_error(post_detect(client, scene, right=smaller), 422, "size_mismatch", "right")
    assert_still_healthy(client, scene)


def test_image_too_small_for_the_network(client, scene) -> None:
    """40 x 40 px at the model's 0.5 resize pads to 32 x 32: under the graph's minimum side."""
    tiny = encode_png(scene["left"][:40, :40])
    err = assert_error(post_detect(client, scene, left=tiny, right=tiny), 422, "image_too_small", "left")
    assert "65" in err["message"]
    ok = encode_png(scene["left"][:130, :130])  # 65 px after the resize: accepted
    crop_camera = {"fx": "721.5", "fy": "721.5", "cx": "65", "cy": "65", "baseline": "0.54"}  # cx, cy inside
    assert post_detect(client, scene, left=ok, right=ok, calib=None, data=crop_camera).status_code == 200
    assert_still_healthy(client, scene)
