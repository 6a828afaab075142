"""The camera of a /detect request (a calib file or intrinsics fields): what is accepted, and the 413 or
422 naming the field for everything else (malformed, missing, non-finite, absurd, not rectified)."""

from __future__ import annotations

import time

import pytest
from tests.support.error_responses import assert_error, assert_still_healthy, post_detect
from tests.support.service import detect_files

from geometry.calib import KITTI_P2, KITTI_P3
from service.errors import ServiceError
from service.request.calibration import read_calib_bytes


def _p(fx=721.5377, cx=320.0, cy=92.0, tx=0.0, tz=0.0, fy=None):
    fy = fx if fy is None else fy
    return [fx, 0, cx, tx, 0, fy, cy, 0, 0, 0, 1, tz]


def _calib(p2, p3) -> str:
    row = lambda v: " ".join(repr(float(x)) for x in v)  # noqa: E731
    return f"P2: {row(p2)}\nP3: {row(p3)}\n"


# --- a calib file -----------------------------------------------------------------------------

@pytest.mark.parametrize("calib, fragment", [
    ("P2: 1 2 3\nP3: 1 2 3\n", "P2 needs 12 values"),
    ("just some text without a colon\n", "expected 'KEY: values'"),
    ("P0: 1 0 0 0 0 1 0 0 0 0 1 0\n", "missing P2"),
    ("P2: " + " ".join(["nan"] * 12) + "\nP3: " + " ".join(["1"] * 12) + "\n", "non-finite"),
])
def test_malformed_calibration(client, scene, calib, fragment) -> None:
    err = assert_error(post_detect(client, scene, calib=calib), 422, "invalid_calibration", "calib")
    assert fragment in err["message"]


def test_non_rectified_calibration(client, scene) -> None:
    p3 = KITTI_P3.copy()
    p3[1, 1] *= 1.01  # fy differs: not a rectified pair
    text = "P2: " + " ".join(map(str, KITTI_P2.ravel())) + "\nP3: " + " ".join(map(str, p3.ravel())) + "\n"
    err = assert_error(post_detect(client, scene, calib=text), 422, "invalid_calibration", "calib")
    assert "rectified" in err["message"]
    right_left = "P2: " + " ".join(map(str, KITTI_P3.ravel())) + "\nP3: " + " ".join(map(str, KITTI_P2.ravel()))
    err = assert_error(post_detect(client, scene, calib=right_left), 422, "invalid_calibration", "calib")
    assert "baseline" in err["message"]
    assert_still_healthy(client, scene)


def test_calibration_not_text(client, scene) -> None:
    files = detect_files(scene["left_png"], scene["right_png"])
    files["calib"] = ("calib.txt", b"\xff\xfe\x00\x81binary", "application/octet-stream")
    assert_error(client.post("/detect", files=files), 422, "invalid_calibration", "calib")


def test_missing_calibration(client, scene) -> None:
    assert_error(post_detect(client, scene, calib=None), 422, "missing_field", "calib")


@pytest.mark.parametrize("p2, p3, quantity", [
    (_p(tx=1e308), _p(tx=-1e308), "baseline"),              # overflowing baseline
    (_p(), _p(tx=-721.5377 * 1e297), "baseline"),           # a 1e297 m baseline
    (_p(fx=1e308), _p(fx=1e308, tx=-1e308 * 0.5), "fx"),    # absurd focal length
    (_p(cx=1e12), _p(cx=1e12, tx=-390.0), "cx"),            # principal point far outside
    (_p(cx=-1e6), _p(cx=-1e6, tx=-390.0), "cx"),
    (_p(tz=5.0), _p(tz=5.0, tx=-390.0), "tz"),
    (_p(), _p(tx=390.0 * 0 - 721.5377 * 12), "baseline"),   # 12 m: over the 10 m cap
])
def test_absurd_calib_file_is_a_422(client, scene, p2, p3, quantity) -> None:
    err = assert_error(post_detect(client, scene, calib=_calib(p2, p3)), 422, field="calib")
    assert quantity in err["message"] and err["code"] == "invalid_calibration"


def test_calib_with_bom_blank_lines_and_crlf_is_accepted(client, scene) -> None:
    text = "\ufeff" + "\r\n\r\n".join(scene["calib"].splitlines()) + "\r\n\r\n"
    files = detect_files(scene["left_png"], scene["right_png"])
    files["calib"] = ("calib.txt", text.encode("utf-8"), "text/plain")
    assert client.post("/detect", files=files).status_code == 200
    assert post_detect(client, scene, calib=None, data={"calib": text}).status_code == 200


def test_calib_size_and_line_caps(client, scene) -> None:
    """A multi-MB calib file is a 413 read only up to the cap (and parsed off the event loop)."""
    huge = scene["calib"] + ("# " + "x" * 70 + "\n") * 40_000  # ~3 MB
    files = detect_files(scene["left_png"], scene["right_png"])
    files["calib"] = ("calib.txt", huge.encode(), "text/plain")
    t0 = time.perf_counter()
    err = assert_error(client.post("/detect", files=files), 413, field="calib")
    assert "limit" in err["message"] and time.perf_counter() - t0 < 10
    many = scene["calib"] + "X: 1\n" * 100
    assert "lines" in assert_error(post_detect(client, scene, calib=many), 422, field="calib")["message"]
    with pytest.raises(ServiceError) as e:
        read_calib_bytes(b"P2: " + b"1 " * 100, max_bytes=10_000, max_lines=10)
    assert e.value.status == 422 and "values" in e.value.message
    assert client.get("/healthz").status_code == 200


# --- intrinsics fields instead of a calib file ------------------------------------------------

def test_partial_intrinsics(client, scene) -> None:
    data = {"fx": 721.5, "fy": 721.5, "cx": 320.0, "cy": 92.0}
    assert_error(post_detect(client, scene, calib=None, data=data), 422, "missing_field", "baseline")


def test_calib_and_intrinsics_together(client, scene) -> None:
    assert_error(post_detect(client, scene, data={"fx": 700.0}), 422, "invalid_field", "fx")


@pytest.mark.parametrize("bad, field", [
    ({"fx": -721.5}, "fx"), ({"fy": 0.0}, "fy"), ({"baseline": -0.5}, "baseline"), ({"cx": -3.0}, "cx"),
    ({"fx": "nan"}, "fx"), ({"baseline": "inf"}, "baseline"),
])
def test_negative_or_nan_intrinsics(client, scene, bad, field) -> None:
    data = {"fx": 721.5, "fy": 721.5, "cx": 320.0, "cy": 92.0, "baseline": 0.54, **bad}
    assert_error(post_detect(client, scene, calib=None, data=data), 422, "invalid_calibration", field)
    assert_still_healthy(client, scene)


def test_non_numeric_intrinsic(client, scene) -> None:
    data = {"fx": "seven hundred", "fy": 721.5, "cx": 320.0, "cy": 92.0, "baseline": 0.54}
    assert_error(post_detect(client, scene, calib=None, data=data), 422, "invalid_field", "fx")


@pytest.mark.parametrize("fields, bad", [
    ({"fx": "1e308"}, "fx"), ({"cx": "1e12"}, "cx"), ({"cx": "-1e6"}, "cx"), ({"cy": "5000"}, "cy"),
    ({"baseline": "1e297"}, "baseline"), ({"baseline": "11"}, "baseline"), ({"fy": "1"}, "fy"),
])
def test_absurd_intrinsics_fields_are_a_422_naming_the_field(client, scene, fields, bad) -> None:
    camera = {"fx": "721.5", "fy": "721.5", "cx": "320", "cy": "92", "baseline": "0.54"}
    assert post_detect(client, scene, calib=None, data=camera).status_code == 200
    err = assert_error(post_detect(client, scene, calib=None, data={**camera, **fields}), 422, field=bad)
    assert err["code"] == "invalid_calibration"
