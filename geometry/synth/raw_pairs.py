"""Raw stereo pairs made from rectified ones with a known rig: what a user's own camera delivers.

The raw left camera is the rectified left camera rotated by ``Ql`` (``x_raw = Ql x_rect``), with
the intrinsics ``K`` and distortion ``D1``; the raw right camera sits ``baseline`` to the right,
rotated by ``Qr``, with ``D2``. Each raw pixel is sampled from the rectified image where its ray
meets it (``cv2.undistortPoints`` into the rectified camera), so the raw images are what the rig
would have seen, up to resampling. The OpenCV calibration of that rig is returned as a FileStorage
YAML, as ``cv2.stereoCalibrate`` would give it. The round-trip tests and ``bench/server_accuracy.py``
(validation sets delivered raw through the server) use it.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from geometry.calib import RectifiedStereo


@dataclass(frozen=True)
class RawRig:
    Ql: np.ndarray
    Qr: np.ndarray
    D1: np.ndarray
    D2: np.ndarray

    @classmethod
    def default(cls) -> "RawRig":
        """About one degree between the cameras, a mild barrel distortion."""
        return cls(Ql=_rotation([0.4, -0.5, 0.2]), Qr=_rotation([-0.3, 0.45, -0.35]),
                   D1=np.array([-0.08, 0.03, 0.0008, -0.0004, 0.0]), D2=np.array([-0.07, 0.025, -0.0006, 0.0003, 0.0]))

    @classmethod
    def draw(cls, rng: np.random.Generator) -> "RawRig":
        """A rig like :meth:`default` with its own small errors: each camera rotated by up to 0.6
        degree about each axis (about a degree between them), radial distortion k1 in
        [-0.12, -0.03], k2 in [0, 0.05], tangential terms up to 1e-3."""
        def distortion() -> np.ndarray:
            return np.array([rng.uniform(-0.12, -0.03), rng.uniform(0.0, 0.05), *rng.uniform(-1e-3, 1e-3, 2), 0.0])

        return cls(Ql=_rotation(rng.uniform(-0.6, 0.6, 3)), Qr=_rotation(rng.uniform(-0.6, 0.6, 3)),
                   D1=distortion(), D2=distortion())


def _rotation(degrees) -> np.ndarray:
    return cv2.Rodrigues(np.radians(np.asarray(degrees, np.float64)).reshape(3, 1))[0]


def raw_view(rect_rgb: np.ndarray, K_rect: np.ndarray, K_raw: np.ndarray, D: np.ndarray, Q: np.ndarray) -> np.ndarray:
    """The raw (distorted, rotated) view of a rectified image: ``x_raw = Q x_rect``."""
    h, w = rect_rgb.shape[:2]
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    raw_px = np.stack([u.ravel(), v.ravel()], -1).reshape(-1, 1, 2)
    # a raw pixel's ray, undistorted, rotated into the rectified camera, projected with its K
    rect_px = cv2.undistortPoints(raw_px, K_raw, D, R=Q.T, P=K_rect).reshape(h, w, 2).astype(np.float32)
    return cv2.remap(rect_rgb, rect_px[..., 0], rect_px[..., 1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)


def make_raw_pair(left_rect: np.ndarray, right_rect: np.ndarray, stereo: RectifiedStereo, rig: RawRig | None = None
                  ) -> tuple[np.ndarray, np.ndarray, str]:
    """(raw left, raw right, the rig's OpenCV YAML) of a rectified pair whose cameras sit at the rect origin
    and ``baseline`` to its right (``geometry.calib.RectifiedStereo.from_intrinsics`` or a synthetic rig)."""
    rig = rig or RawRig.default()
    K = stereo.P2[:, :3].copy()
    left = raw_view(left_rect, K, K, rig.D1, rig.Ql)
    right = raw_view(right_rect, K, K, rig.D2, rig.Qr)
    b = stereo.baseline_m
    R = rig.Qr @ rig.Ql.T
    T = -b * rig.Qr @ np.array([1.0, 0.0, 0.0])
    fs = cv2.FileStorage(".yml", cv2.FILE_STORAGE_WRITE | cv2.FILE_STORAGE_MEMORY)
    for name, value in (("K1", K), ("D1", rig.D1.reshape(1, -1)), ("K2", K), ("D2", rig.D2.reshape(1, -1)),
                        ("R", R), ("T", T.reshape(3, 1))):
        fs.write(name, value)
    h, w = left_rect.shape[:2]
    fs.write("image_width", int(w))
    fs.write("image_height", int(h))
    return left, right, fs.releaseAndGetString()
