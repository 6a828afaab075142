"""KITTI calibration files and the rectified stereo camera built from them.

Frames: ``rect`` is KITTI's rectified reference frame (camera 0 after R0_rect), the frame in which
P2 and P3 project and in which KITTI labels give locations. ``velo`` is the LiDAR frame.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from geometry.errors import CalibrationError, KittiFormatError
from geometry.shapes import check_shape

# Relative tolerance on fx, fy, cy (and the zero entries) when checking that P2/P3 are rectified.
_RECTIFIED_RTOL = 1e-6

_CALIB_SHAPES = {
    "P0": (3, 4), "P1": (3, 4), "P2": (3, 4), "P3": (3, 4),
    "R0_rect": (3, 3), "Tr_velo_to_cam": (3, 4), "Tr_imu_to_velo": (3, 4),
}
_REQUIRED = ("P2", "P3")
# Names used by KITTI's tracking and raw-data calib files for the same matrices.
_ALIASES = {"R_rect": "R0_rect", "Tr_velo_cam": "Tr_velo_to_cam", "Tr_imu_velo": "Tr_imu_to_velo"}


@dataclass(frozen=True)
class KittiCalib:
    """All matrices of a KITTI object calib file (missing optional ones are ``None``).

    P0..P3: (3, 4) float64 projection matrices from ``rect`` to each camera's pixels.
    R0_rect: (3, 3) float64 rectifying rotation; ``Tr_velo_to_cam``: (3, 4), velo to camera 0.
    """

    P2: np.ndarray
    P3: np.ndarray
    P0: np.ndarray | None = None
    P1: np.ndarray | None = None
    R0_rect: np.ndarray | None = None
    Tr_velo_to_cam: np.ndarray | None = None
    Tr_imu_to_velo: np.ndarray | None = None
    extra: dict = field(default_factory=dict)

    @property
    def stereo(self) -> "RectifiedStereo":
        return RectifiedStereo(self.P2, self.P3)

    def rect_from_velo(self) -> np.ndarray:
        """(4, 4) float64 transform taking homogeneous LiDAR points to the ``rect`` frame."""
        if self.Tr_velo_to_cam is None:
            raise CalibrationError("calibration has no Tr_velo_to_cam")
        r0 = np.eye(4)
        r0[:3, :3] = self.R0_rect if self.R0_rect is not None else np.eye(3)
        tr = np.eye(4)
        tr[:3, :4] = self.Tr_velo_to_cam
        return r0 @ tr

    def to_text(self) -> str:
        """The calib in KITTI's text layout (the keys present, in KITTI's order)."""
        lines = []
        for key in ("P0", "P1", "P2", "P3", "R0_rect", "Tr_velo_to_cam", "Tr_imu_to_velo"):
            mat = getattr(self, key)
            if mat is not None:
                lines.append(f"{key}: " + " ".join(f"{v:.12e}" for v in np.asarray(mat).ravel()))
        return "\n".join(lines) + "\n"


def parse_calib(text: str, source: str = "<calib>") -> KittiCalib:
    """Parse the text of a KITTI calib file. Raises :class:`KittiFormatError` on malformed input."""
    mats: dict[str, np.ndarray] = {}
    extra: dict[str, np.ndarray] = {}
    for lineno, raw in enumerate(text.splitlines(), start=1):
        line = raw.strip()
        if not line:
            continue
        if ":" not in line:
            raise KittiFormatError(source, lineno, f"expected 'KEY: values', got {line[:40]!r}")
        key, _, values = line.partition(":")
        key = key.strip()
        if not key:
            raise KittiFormatError(source, lineno, "empty key before ':'")
        key = _ALIASES.get(key, key)
        try:
            nums = np.array([float(v) for v in values.split()], dtype=np.float64)
        except ValueError:
            raise KittiFormatError(source, lineno, f"non-numeric value in {key}") from None
        if not np.all(np.isfinite(nums)):
            raise KittiFormatError(source, lineno, f"non-finite value in {key}")
        if key in _CALIB_SHAPES:
            shape = _CALIB_SHAPES[key]
            if nums.size != shape[0] * shape[1]:
                raise KittiFormatError(
                    source, lineno, f"{key} needs {shape[0] * shape[1]} values, got {nums.size}")
            if key in mats:
                raise KittiFormatError(source, lineno, f"{key} appears twice")
            mats[key] = nums.reshape(shape)
        else:
            extra[key] = nums
    for key in _REQUIRED:
        if key not in mats:
            raise KittiFormatError(source, None, f"missing {key}")
    calib = KittiCalib(**mats, extra=extra)
    try:
        RectifiedStereo(calib.P2, calib.P3)
    except CalibrationError as exc:
        raise KittiFormatError(source, None, str(exc)) from None
    return calib


def read_calib(path: str | Path) -> KittiCalib:
    path = Path(path)
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as exc:
        raise KittiFormatError(str(path), None, f"cannot read: {exc}") from None
    return parse_calib(text, str(path))


class RectifiedStereo:
    """A rectified stereo pair given by KITTI's P2 (left) and P3 (right) projection matrices.

    Both matrices are kept whole, P2's own translation included: KITTI's P2 is not ``K [I | 0]``
    (its last column is about (44.9, 0.22, 0.0027)), and dropping it moves boxes by ~6 cm.

    Raises :class:`CalibrationError` unless P2 and P3 share fx, fy, cy, have zero skew and no
    rotation between them (same left 3x3 block) and a positive baseline.
    """

    def __init__(self, P2: np.ndarray, P3: np.ndarray) -> None:
        # own copies: they are made read-only below, which must not freeze the caller's arrays
        P2 = np.array(P2, dtype=np.float64, copy=True)
        P3 = np.array(P3, dtype=np.float64, copy=True)
        check_shape(P2, (3, 4), "P2")
        check_shape(P3, (3, 4), "P3")
        if not (np.all(np.isfinite(P2)) and np.all(np.isfinite(P3))):
            raise CalibrationError("P2/P3 contain non-finite values")
        fx, fy = P2[0, 0], P2[1, 1]
        if not (fx > 0 and fy > 0):
            raise CalibrationError(f"focal lengths must be positive, got fx={fx}, fy={fy}")
        scale = max(abs(fx), abs(fy), 1.0)
        tol = _RECTIFIED_RTOL * scale
        for name, a, b in (("fx", P2[0, 0], P3[0, 0]), ("fy", P2[1, 1], P3[1, 1]), ("cy", P2[1, 2], P3[1, 2])):
            if abs(a - b) > tol:
                raise CalibrationError(
                    f"P2 and P3 are not a rectified pair: {name} differs ({a} vs {b})")
        for P, pname in ((P2, "P2"), (P3, "P3")):
            if abs(P[0, 1]) > tol or abs(P[1, 0]) > tol or np.any(np.abs(P[2, :3] - [0, 0, 1]) > _RECTIFIED_RTOL):
                raise CalibrationError(f"{pname} must have zero skew and a last row (0, 0, 1, tz)")
        baseline = _baseline(P2, P3)
        if not baseline > 0:
            raise CalibrationError(f"baseline must be positive (right camera to the right), got {baseline}")
        self.P2 = P2
        self.P3 = P3
        self.P2.setflags(write=False)
        self.P3.setflags(write=False)

    @classmethod
    def from_intrinsics(cls, fx: float, fy: float, cx: float, cy: float, baseline_m: float) -> "RectifiedStereo":
        """A pair from plain intrinsics; the ``rect`` frame is then the left camera's frame."""
        vals = np.array([fx, fy, cx, cy, baseline_m], dtype=np.float64)
        if not np.all(np.isfinite(vals)):
            raise CalibrationError("fx, fy, cx, cy and baseline must be finite numbers")
        if fx <= 0 or fy <= 0:
            raise CalibrationError(f"fx and fy must be positive, got fx={fx}, fy={fy}")
        if baseline_m <= 0:
            raise CalibrationError(f"baseline must be positive metres, got {baseline_m}")
        if cx < 0 or cy < 0:
            raise CalibrationError(f"cx and cy must be non-negative pixels, got cx={cx}, cy={cy}")
        K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
        P2 = np.hstack([K, np.zeros((3, 1))])
        P3 = np.hstack([K, np.array([[-fx * baseline_m], [0.0], [0.0]])])
        return cls(P2, P3)

    # --- intrinsics -------------------------------------------------------------------------
    @property
    def fx(self) -> float:
        return float(self.P2[0, 0])

    @property
    def fy(self) -> float:
        return float(self.P2[1, 1])

    @property
    def cx(self) -> float:
        return float(self.P2[0, 2])

    @property
    def cy(self) -> float:
        return float(self.P2[1, 2])

    @property
    def baseline_m(self) -> float:
        """``(P2[0,3] - P3[0,3]) / P2[0,0]``: 0.5327 m for KITTI."""
        return float(_baseline(self.P2, self.P3))

    @property
    def left_translation(self) -> np.ndarray:
        """(3,) the left camera's offset in ``rect`` (:func:`camera_offset` of P2)."""
        return camera_offset(self.P2)

    @property
    def right_translation(self) -> np.ndarray:
        """(3,) the right camera's offset in ``rect`` (:func:`camera_offset` of P3)."""
        return camera_offset(self.P3)

    # --- projection -------------------------------------------------------------------------
    def project_left(self, xyz_in_rect: np.ndarray) -> np.ndarray:
        """(*, 3) points in ``rect`` -> (*, 2) left-image pixels (u, v)."""
        return _project(self.P2, xyz_in_rect)

    def project_right(self, xyz_in_rect: np.ndarray) -> np.ndarray:
        """(*, 3) points in ``rect`` -> (*, 2) right-image pixels (u, v)."""
        return _project(self.P3, xyz_in_rect)

    def to_kitti_calib(self) -> KittiCalib:
        eye = np.eye(3)
        return KittiCalib(P2=self.P2.copy(), P3=self.P3.copy(), P0=self.P2.copy(), P1=self.P3.copy(),
                          R0_rect=eye, Tr_velo_to_cam=np.hstack([eye, np.zeros((3, 1))]),
                          Tr_imu_to_velo=np.hstack([eye, np.zeros((3, 1))]))

    def __repr__(self) -> str:
        return (f"RectifiedStereo(fx={self.fx:.4f}, fy={self.fy:.4f}, cx={self.cx:.4f}, cy={self.cy:.4f}, "
                f"baseline_m={self.baseline_m:.4f})")


def camera_offset(P: np.ndarray) -> np.ndarray:
    """(3,) float64 offset ``o`` of the camera of a rectified ``P`` (3, 4) in ``rect``:
    ``xyz_in_camera = xyz_in_rect + o``.

    For P = [[fx, 0, cx, t0], [0, fy, cy, t1], [0, 0, 1, t2]] = K [I | o], the pixel of X is
    ``u = (fx X + cx Z + t0) / (Z + t2)``, so ``(u - cx) / fx = (X + (t0 - cx t2) / fx) / (Z + t2)``
    and ``o = ((t0 - cx t2) / fx, (t1 - cy t2) / fy, t2)``.
    """
    fx, fy, cx, cy = P[0, 0], P[1, 1], P[0, 2], P[1, 2]
    t = P[:, 3]
    return np.array([(t[0] - cx * t[2]) / fx, (t[1] - cy * t[2]) / fy, t[2]], dtype=np.float64)


def _baseline(P2: np.ndarray, P3: np.ndarray) -> float:
    """The baseline in metres as KITTI's devkit computes it: ``(P2[0,3] - P3[0,3]) / fx``."""
    return (P2[0, 3] - P3[0, 3]) / P2[0, 0]


def _project(P: np.ndarray, xyz: np.ndarray) -> np.ndarray:
    xyz = np.asarray(xyz, dtype=np.float64)
    check_shape(xyz, ("*", 3), "xyz_in_rect")
    uvw = xyz @ P[:, :3].T + P[:, 3]
    return uvw[..., :2] / uvw[..., 2:3]


# KITTI's calib of the 2011-09-26 recordings (the demo frame's, and the synthetic scenes').
KITTI_P2 = np.array([[7.215377e02, 0.0, 6.095593e02, 4.485728e01],
                     [0.0, 7.215377e02, 1.728540e02, 2.163791e-01],
                     [0.0, 0.0, 1.0, 2.745884e-03]])
KITTI_P3 = np.array([[7.215377e02, 0.0, 6.095593e02, -3.395242e02],
                     [0.0, 7.215377e02, 1.728540e02, 2.199936e00],
                     [0.0, 0.0, 1.0, 2.729905e-03]])
