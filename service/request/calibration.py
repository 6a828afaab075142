"""The /detect calibration: read with caps, parsed off the event loop, one rule set for both forms.

A calibration text (file part or text field) is capped in bytes (413); a KITTI calib text also in
non-blank lines, key length and values per line (422) before it is parsed; a UTF-8 byte order mark,
CRLF line ends and blank lines are accepted. An OpenCV stereo calibration (YAML, XML or JSON:
:mod:`geometry.stereo_calibration`) describes a raw rig: the pair is rectified first
(:mod:`service.inference.rectifier`) and the rules below apply to the rectified pair.
Whichever way the camera came (calib text or ``fx, fy, cx, cy, baseline``),
:func:`check_camera` applies the same rules once the image size is known, so that an absurd but
finite camera is a 422 naming the field instead of boxes a 1e305 m away:

- every entry of P2 and P3, and the baseline derived from them, is finite;
- baseline in (0, ``MAX_BASELINE_M``] metres;
- fx and fy between ``FOCAL_MIN`` and ``FOCAL_MAX`` times the image's longer side (a horizontal field
  of view between about 1 and 170 degrees), fy within a factor ``FOCAL_ASPECT_MAX`` of fx;
- principal point (cx, cy) inside the image: ``0 <= cx <= width``, ``0 <= cy <= height``;
- the cameras' offsets from the ``rect`` origin: ``|tz| <= MAX_TZ_M`` and ``|tx|, |ty| <=
  MAX_BASELINE_M`` metres (KITTI: 6 mm and 6 cm).
"""

from __future__ import annotations

import math

import numpy as np

from geometry.calib import RectifiedStereo, camera_offset, parse_calib
from geometry.errors import CalibrationError, KittiFormatError
from geometry.stereo_calibration import StereoCalibration, looks_like_opencv, parse_stereo_calibration
from service.errors import ServiceError, calibration_error, too_large

MAX_BASELINE_M = 10.0
FOCAL_MIN = 0.05
FOCAL_MAX = 50.0
FOCAL_ASPECT_MAX = 4.0
MAX_TZ_M = 1.0
MAX_KEY_CHARS = 32
MAX_VALUES_PER_LINE = 16


def read_calib_bytes(raw: bytes, *, max_bytes: int, max_lines: int, field: str = "calib") -> str:
    """Bytes of a calib text -> str, within the caps (413 over ``max_bytes``, else 422)."""
    if len(raw) > max_bytes:
        raise too_large(field, f"{field}: the calibration exceeds the limit of {max_bytes} bytes")
    try:
        text = raw.decode("utf-8-sig")  # a byte order mark is not part of the first key
    except UnicodeDecodeError:
        raise ServiceError(422, "invalid_calibration", f"{field}: not a UTF-8 text file", field) from None
    if looks_like_opencv(text):
        return text  # an OpenCV document: its parser is bounded by the byte cap, its lines are not KITTI's
    lines = [line for line in text.splitlines() if line.strip()]
    if len(lines) > max_lines:
        raise ServiceError(422, "invalid_calibration",
                           f"{field}: {len(lines)} lines exceed the limit of {max_lines}", field)
    for lineno, line in enumerate(lines, start=1):
        key, _, values = line.partition(":")
        if len(key.strip()) > MAX_KEY_CHARS:
            raise ServiceError(422, "invalid_calibration",
                               f"{field}: line {lineno}: a key longer than {MAX_KEY_CHARS} characters", field)
        if len(values.split(None, MAX_VALUES_PER_LINE)) > MAX_VALUES_PER_LINE:
            raise ServiceError(422, "invalid_calibration",
                               f"{field}: line {lineno}: more than {MAX_VALUES_PER_LINE} values", field)
    return text


def stereo_from_text(text: str, field: str = "calib") -> RectifiedStereo:
    """P2/P3 of a KITTI calib text (422 on a malformed file or a non-rectified pair)."""
    try:
        return parse_calib(text, field).stereo
    except (CalibrationError, KittiFormatError) as exc:
        raise calibration_error(exc, field) from None


def camera_from_text(text: str, field: str = "calib") -> RectifiedStereo | StereoCalibration:
    """A calibration text's camera: a rectified pair (KITTI calib file) or a raw rig to rectify (an
    OpenCV stereo calibration, :mod:`geometry.stereo_calibration`); 422 naming what is wrong."""
    if not looks_like_opencv(text):
        return stereo_from_text(text, field)
    try:
        return parse_stereo_calibration(text, field)
    except CalibrationError as exc:
        raise calibration_error(exc, field) from None


def _fmt(v: float) -> str:
    return f"{v:.6g}"


def check_camera(stereo: RectifiedStereo, width: int, height: int, *, from_form: bool) -> None:
    """422 unless the camera passes the rules of this module for a ``width`` x ``height`` image.

    ``from_form``: the camera came from the intrinsics fields, so the error names ``fx``, ``cx``,
    ``baseline``, ... ; otherwise it names ``calib`` and says which quantity of P2/P3 is at fault."""

    def fail(quantity: str, message: str) -> None:
        field = quantity if from_form else "calib"
        where = quantity if from_form else f"calib: {quantity} of P2/P3"
        raise ServiceError(422, "invalid_calibration", f"{where}: {message}", field)

    P2, P3 = stereo.P2, stereo.P3
    if not (np.all(np.isfinite(P2)) and np.all(np.isfinite(P3))):
        fail("fx", "non-finite entries")
    fx, fy, cx, cy = stereo.fx, stereo.fy, stereo.cx, stereo.cy
    with np.errstate(all="ignore"):
        baseline = stereo.baseline_m
    if not math.isfinite(baseline) or not 0.0 < baseline <= MAX_BASELINE_M:
        fail("baseline", f"{_fmt(baseline)} m is outside (0, {MAX_BASELINE_M:g}] m")
    side = float(max(width, height))
    for name, f in (("fx", fx), ("fy", fy)):
        if not FOCAL_MIN * side <= f <= FOCAL_MAX * side:
            fail(name, f"{_fmt(f)} px is outside [{_fmt(FOCAL_MIN * side)}, {_fmt(FOCAL_MAX * side)}] px "
                       f"({FOCAL_MIN:g} to {FOCAL_MAX:g} times the image's longer side, {int(side)} px)")
    if not 1.0 / FOCAL_ASPECT_MAX <= fy / fx <= FOCAL_ASPECT_MAX:
        fail("fy", f"fy/fx = {_fmt(fy / fx)} is outside [{1 / FOCAL_ASPECT_MAX:g}, {FOCAL_ASPECT_MAX:g}]")
    if not 0.0 <= cx <= width:
        fail("cx", f"{_fmt(cx)} px is outside the image (0 to {width} px)")
    if not 0.0 <= cy <= height:
        fail("cy", f"{_fmt(cy)} px is outside the image (0 to {height} px)")
    for P, name in ((P2, "P2"), (P3, "P3")):
        tz = float(P[2, 3])
        if not abs(tz) <= MAX_TZ_M:
            fail("tz", f"{name} tz = {_fmt(tz)} m exceeds {MAX_TZ_M:g} m")
        with np.errstate(all="ignore"):
            tx, ty, _ = camera_offset(P)
        if not (abs(tx) <= MAX_BASELINE_M + baseline and abs(ty) <= MAX_BASELINE_M):
            fail("tx", f"{name}'s camera is {_fmt(tx)}, {_fmt(ty)} m from the rect origin "
                       f"(more than {MAX_BASELINE_M:g} m)")
