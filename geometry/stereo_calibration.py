"""An OpenCV stereo calibration, as ``cv2.stereoCalibrate`` returns it, read from a file.

The file is an OpenCV ``FileStorage`` document (YAML, XML or JSON, as OpenCV 4 and 5 write them;
read with ``cv2.FileStorage``) or plain JSON whose matrices are nested lists. It holds ``K1``, ``D1``,
``K2``, ``D2``, ``R``, ``T`` in the shapes and meaning of ``cv2.stereoCalibrate`` (``M1``/``M2`` are
accepted for ``K1``/``K2``, as OpenCV's stereo sample writes them; ``T`` in metres: a point ``X1`` of
the first camera's frame is ``R X1 + T`` in the second's), and optionally ``image_width`` and
``image_height`` (the size the calibration was made at). Only the pinhole distortion model
(4, 5, 8, 12 or 14 coefficients) is read; a ``distortion_model`` other than that is refused.

:func:`parse_stereo_calibration` checks what can be checked without the images (shapes, finite
values, positive focal lengths, a skew under 0.1 fx, a baseline of 1 cm to 5 m, cameras rotated at
most 15 degrees against each other); :mod:`geometry.rectification` the rest.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass

import cv2
import numpy as np

from geometry.errors import CalibrationError

MIN_BASELINE_M = 0.01
MAX_BASELINE_M = 5.0
MAX_ROTATION_DEG = 15.0
MAX_SKEW = 0.1  # |K[0, 1]| / fx
DISTORTION_LENGTHS = (4, 5, 8, 12, 14)
# names a matrix may go by, first the one cv2.stereoCalibrate's outputs are called by
_NAMES = {"K1": ("K1", "M1"), "D1": ("D1",), "K2": ("K2", "M2"), "D2": ("D2",), "R": ("R",), "T": ("T",)}
_PINHOLE_MODELS = ("", "pinhole", "plumb_bob", "rational_polynomial", "radtan", "brown", "brown_conrady", "opencv")
# no matrix of a stereo calibration has more entries than this: larger ones are refused before
# OpenCV allocates them (a hostile file can declare 3e8 x 3e8)
_MAX_ENTRIES = 16


@dataclass(frozen=True)
class StereoCalibration:
    """K1, K2: (3, 3) float64; D1, D2: (n,) float64; R: (3, 3); T: (3,) metres;
    image_size: (width, height) the calibration was made at, or None (then: the submitted size)."""

    K1: np.ndarray
    D1: np.ndarray
    K2: np.ndarray
    D2: np.ndarray
    R: np.ndarray
    T: np.ndarray
    image_size: tuple[int, int] | None = None

    @property
    def baseline_m(self) -> float:
        return float(np.linalg.norm(self.T))

    @property
    def rotation_deg(self) -> float:
        """The angle of the rotation between the two cameras."""
        return float(np.degrees(np.linalg.norm(cv2.Rodrigues(self.R)[0])))

    def key(self) -> bytes:
        """Bytes that identify the calibration (for caches)."""
        size = np.asarray(self.image_size or (0, 0), dtype=np.float64)
        return b"".join(np.ascontiguousarray(a, dtype=np.float64).tobytes()
                        for a in (self.K1, self.D1, self.K2, self.D2, self.R, self.T, size))


def looks_like_opencv(text: str) -> bool:
    """Whether a calibration text is an OpenCV document (else: a KITTI calib file)."""
    head = text.lstrip("\ufeff \t\r\n")[:64]
    return head.startswith(("%YAML", "<?xml", "{", "<opencv_storage"))


def parse_stereo_calibration(text: str, field: str = "calib") -> StereoCalibration:
    """The calibration of an OpenCV document; :class:`CalibrationError` naming ``field`` and the
    matrix at fault otherwise."""
    if "\x00" in text:
        raise CalibrationError(f"{field}: the calibration contains NUL characters")
    stripped = text.lstrip("\ufeff \t\r\n")
    values = _plain_json(stripped, field) if stripped.startswith("{") else None
    if values is None:
        values = _file_storage(stripped, field)
    return _checked(values, field)


def _plain_json(text: str, field: str) -> dict | None:
    """A JSON document's matrices (nested lists or OpenCV's ``opencv-matrix`` objects) as arrays;
    None when the text is not JSON (then it goes to ``cv2.FileStorage``)."""
    try:
        doc = json.loads(text)
    except (ValueError, RecursionError):
        return None
    if not isinstance(doc, dict):
        raise CalibrationError(f"{field}: a JSON calibration must be an object with K1, D1, K2, D2, R, T")
    out: dict = {}
    for key, value in doc.items():
        if isinstance(value, dict) and "data" in value:
            rows, cols, data = value.get("rows"), value.get("cols"), value.get("data")
            if not (isinstance(rows, int) and isinstance(cols, int) and isinstance(data, list)
                    and 0 < rows * cols <= _MAX_ENTRIES and len(data) == rows * cols):
                if key in _ALL_NAMES:
                    raise CalibrationError(f"{field}: {key} is not a matrix of at most {_MAX_ENTRIES} numbers")
                continue
            out[key] = _numbers(data, key, field).reshape(rows, cols)
        elif isinstance(value, list):
            out[key] = _numbers(value, key, field)
        else:
            out[key] = value
    return out


def _numbers(value, key: str, field: str) -> np.ndarray:
    try:
        arr = np.array(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise CalibrationError(f"{field}: {key} must hold numbers only") from None
    if arr.size > _MAX_ENTRIES or arr.ndim > 2:
        raise CalibrationError(f"{field}: {key} is not a matrix of at most {_MAX_ENTRIES} numbers")
    return arr


def _file_storage(text: str, field: str) -> dict:
    """The matrices and scalars of an OpenCV FileStorage document (YAML, XML, JSON)."""
    try:
        fs = cv2.FileStorage(text, cv2.FILE_STORAGE_READ | cv2.FILE_STORAGE_MEMORY)
        root = fs.root()
        if not root.isMap():
            raise CalibrationError(f"{field}: not a KITTI calib file nor an OpenCV stereo calibration "
                                   "(YAML, XML or JSON with K1, D1, K2, D2, R, T)")
        out: dict = {}
        for key in root.keys():
            node = root.getNode(key)
            if node.isMap():
                rows, cols = node.getNode("rows"), node.getNode("cols")
                if not (rows.isInt() and cols.isInt() and 0 < rows.real() * cols.real() <= _MAX_ENTRIES):
                    if key in _ALL_NAMES:
                        raise CalibrationError(f"{field}: {key} is not a matrix of at most {_MAX_ENTRIES} numbers")
                    continue
                mat = node.mat()
                out[key] = None if mat is None else np.asarray(mat, dtype=np.float64)
            elif node.isSeq():
                if node.size() > _MAX_ENTRIES:
                    raise CalibrationError(f"{field}: {key} is not a matrix of at most {_MAX_ENTRIES} numbers")
                items = [node.at(i) for i in range(node.size())]
                if not all(item.isReal() or item.isInt() for item in items):
                    raise CalibrationError(f"{field}: {key} must hold numbers only")
                out[key] = np.array([item.real() for item in items], dtype=np.float64)
            elif node.isInt() or node.isReal():
                out[key] = node.real()
            elif node.isString():
                out[key] = node.string()
        return out
    except (cv2.error, SystemError) as exc:
        # a parse error inside the constructor reaches Python as a SystemError caused by the cv2.error
        cause = exc.__cause__ if isinstance(exc, SystemError) and exc.__cause__ is not None else exc
        text = str(cause).strip()
        # "OpenCV(5.1.0) /path/persistence_yml.cpp:684: error: (-212:Parsing error) ..." -> after "error: "
        reason = text.rsplit("error: ", 1)[-1].splitlines()[0] if text else type(cause).__name__
        raise CalibrationError(f"{field}: not a KITTI calib file nor a readable OpenCV stereo calibration "
                               f"({reason[:160]})") from None


_ALL_NAMES = frozenset(name for names in _NAMES.values() for name in names)


def _matrix(values: dict, name: str, field: str) -> np.ndarray:
    present = [n for n in _NAMES[name] if n in values]
    if not present:
        raise CalibrationError(f"{field}: the stereo calibration has no {' or '.join(_NAMES[name])}")
    arr = values[present[0]]
    if not isinstance(arr, np.ndarray):
        raise CalibrationError(f"{field}: {present[0]} must be a matrix")
    if not np.all(np.isfinite(arr)):
        raise CalibrationError(f"{field}: {present[0]} holds a value that is not a finite number")
    return arr


def _checked(values: dict, field: str) -> StereoCalibration:
    model = values.get("distortion_model", "")
    if not isinstance(model, str) or model.strip().lower() not in _PINHOLE_MODELS:
        raise CalibrationError(f"{field}: distortion_model {model!r} is not supported: only the pinhole model "
                               f"(D1/D2 with {', '.join(map(str, DISTORTION_LENGTHS))} coefficients); "
                               "fisheye calibrations are not")
    K = {}
    for name in ("K1", "K2"):
        k = _matrix(values, name, field)
        if k.shape != (3, 3):
            raise CalibrationError(f"{field}: {name} must be a 3x3 matrix, got shape {k.shape}")
        if not (k[0, 0] > 0 and k[1, 1] > 0):
            raise CalibrationError(f"{field}: {name} has a focal length that is not positive "
                                   f"(fx={k[0, 0]:.6g}, fy={k[1, 1]:.6g})")
        if np.any(np.abs(k[2] - [0, 0, 1]) > 1e-9) or abs(k[1, 0]) > 1e-9:
            raise CalibrationError(f"{field}: {name} is not a camera matrix (last row (0, 0, 1), no [1, 0] entry)")
        if abs(k[0, 1]) > MAX_SKEW * k[0, 0]:
            # OpenCV's model has no skew; a tenth of fx is pixel axes 84 degrees apart, which no sensor has
            raise CalibrationError(f"{field}: {name} has a skew [0, 1] of {k[0, 1]:.6g} px, more than "
                                   f"{MAX_SKEW:g} x fx: not a camera matrix")
        K[name] = k
    D = {}
    for name in ("D1", "D2"):
        d = _matrix(values, name, field).ravel()
        if d.size not in DISTORTION_LENGTHS:
            raise CalibrationError(f"{field}: {name} must have {', '.join(map(str, DISTORTION_LENGTHS))} "
                                   f"coefficients (the pinhole model), got {d.size}")
        D[name] = d
    R = _matrix(values, "R", field)
    if R.size == 3:  # a Rodrigues vector, as cv2.stereoCalibrate's callers sometimes save it
        R = cv2.Rodrigues(R.reshape(3, 1))[0]
        if not np.all(np.isfinite(R)):  # a vector of ~1e308 radians gives NaN, which the checks below let by
            raise CalibrationError(f"{field}: R: the Rodrigues vector does not give a rotation "
                                   "(its angle is too large)")
    if R.shape != (3, 3):
        raise CalibrationError(f"{field}: R must be a 3x3 rotation matrix (or a Rodrigues 3-vector), got shape {R.shape}")
    if np.abs(R @ R.T - np.eye(3)).max() > 1e-3 or np.linalg.det(R) < 0.99:
        raise CalibrationError(f"{field}: R is not a rotation matrix (R R^T = I, det R = 1)")
    T = _matrix(values, "T", field).ravel()
    if T.size != 3:
        raise CalibrationError(f"{field}: T must have 3 entries (metres), got {T.size}")
    size = _image_size(values, field)
    calib = StereoCalibration(K["K1"], D["D1"], K["K2"], D["D2"], R, T, size)
    if not MIN_BASELINE_M <= calib.baseline_m <= MAX_BASELINE_M:
        raise CalibrationError(f"{field}: T: the baseline |T| = {calib.baseline_m:.4g} m is outside "
                               f"[{MIN_BASELINE_M}, {MAX_BASELINE_M}] m (T is in metres)")
    if calib.rotation_deg > MAX_ROTATION_DEG:
        raise CalibrationError(f"{field}: R: the cameras are rotated {calib.rotation_deg:.1f} degrees against "
                               f"each other (at most {MAX_ROTATION_DEG:g})")
    if abs(T[0]) < 0.5 * calib.baseline_m:
        raise CalibrationError(f"{field}: T = {np.round(T, 4).tolist()} m is not a side-by-side rig "
                               "(the baseline must be mostly along x)")
    if T[0] > 0:
        raise CalibrationError(f"{field}: T = {np.round(T, 4).tolist()} m puts the second camera to the left of the "
                               "first: the first camera (K1, D1) must be the left one")
    return calib


def _image_size(values: dict, field: str) -> tuple[int, int] | None:
    w, h = values.get("image_width"), values.get("image_height")
    if w is None and h is None:
        return None
    if not all(isinstance(v, (int, float)) and math.isfinite(v) and v == int(v) and 1 <= v <= 100_000 for v in (w, h)):
        raise CalibrationError(f"{field}: image_width and image_height must both be positive whole pixels "
                               f"(got {w!r}, {h!r})")
    return int(w), int(h)
