"""A raw stereo pair made rectified, and 3D answers taken back to the raw left camera.

:func:`rectify` turns a :class:`~geometry.stereo_calibration.StereoCalibration` and the submitted
image size into a :class:`Rectification`: ``cv2.stereoRectify`` with ``CALIB_ZERO_DISPARITY`` and
``alpha=0`` (the rectified images hold valid pixels only, no black borders), the undistort-rectify
maps of both cameras (``cv2.initUndistortRectifyMap``, fixed-point), and the rectified pair as a
:class:`~geometry.calib.RectifiedStereo` (its ``rect`` frame is the rectified left camera's).
Refused (:class:`CalibrationError`): an image size other than the calibration's, and a rig whose
rectification keeps under half of the image valid (measured with ``alpha=1``: the share of the
rectified image that all of both cameras' pixels cover).

A point of the rectified left camera's frame is ``R1^T x`` in the raw left camera's frame
(``R1`` from ``cv2.stereoRectify``); :meth:`Rectification.to_raw_points`, :meth:`to_raw_yaw` and
:meth:`project_raw` do that and project into the raw (distorted) left image.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import cv2
import numpy as np

from geometry.boxes3d import alpha_from_ry, wrap_angle
from geometry.calib import RectifiedStereo
from geometry.errors import CalibrationError
from geometry.pipeline.objects3d import Objects3D
from geometry.stereo_calibration import StereoCalibration

MIN_VALID_FRACTION = 0.5


@dataclass(frozen=True)
class Rectification:
    """R1: (3, 3) rotation of the raw left camera into the rectified one; stereo: the rectified pair
    (P2 = cv2's P1, P3 = cv2's P2); size: (width, height) of raw and rectified images;
    valid_fraction: share of the rectified image that both cameras fully cover (alpha=1);
    maps: ((map1, map2) left, (map1, map2) right) for ``cv2.remap``."""

    calibration: StereoCalibration
    size: tuple[int, int]
    R1: np.ndarray
    stereo: RectifiedStereo
    valid_fraction: float
    maps: tuple[tuple[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]]

    @property
    def nbytes(self) -> int:
        return int(sum(m.nbytes for pair in self.maps for m in pair))

    def rectify_images(self, left_rgb: np.ndarray, right_rgb: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The raw (H, W, 3) images -> the rectified ones (bilinear)."""
        out = []
        for img, (m1, m2) in zip((left_rgb, right_rgb), self.maps):
            out.append(cv2.remap(img, m1, m2, interpolation=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT))
        return out[0], out[1]

    def to_raw_points(self, points_rect: np.ndarray) -> np.ndarray:
        """(..., 3) points of the rectified left camera's frame -> the raw left camera's frame."""
        return np.asarray(points_rect, dtype=np.float64) @ self.R1

    def to_raw_yaw(self, rotation_y: np.ndarray) -> np.ndarray:
        """KITTI yaws (about the rectified y axis) -> the yaw of each heading projected onto the raw
        camera's x-z plane."""
        ry = np.asarray(rotation_y, dtype=np.float64)
        heading = np.stack([np.cos(ry), np.zeros_like(ry), -np.sin(ry)], axis=-1) @ self.R1
        return np.arctan2(-heading[..., 2], heading[..., 0])

    def to_raw_frame(self, objects: Objects3D) -> Objects3D:
        """3D boxes of the rectified frame -> the raw left camera's frame: locations and corners
        rotated, yaws of the headings projected onto the raw x-z plane, alphas from those."""
        location = self.to_raw_points(objects.location)
        rotation_y = self.to_raw_yaw(objects.rotation_y)
        return replace(objects, location=location, rotation_y=wrap_angle(rotation_y),
                       alpha=alpha_from_ry(rotation_y, location[:, 0], location[:, 2]),
                       corners=self.to_raw_points(objects.corners))

    def public(self) -> dict:
        """The ``rectified`` record of a result: the rectified images' size and projection matrices."""
        return {"width": self.size[0], "height": self.size[1], "P1": np.round(self.stereo.P2, 6).tolist(),
                "P2": np.round(self.stereo.P3, 6).tolist(), "valid_fraction": round(self.valid_fraction, 4)}

    def project_left(self, points_raw: np.ndarray) -> np.ndarray:
        """What ``RectifiedStereo.project_left`` is for a rectified pair: raw-frame points into the
        submitted (raw) left image (:meth:`project_raw`)."""
        return self.project_raw(points_raw)

    def project_raw(self, points_raw: np.ndarray) -> np.ndarray:
        """(..., 3) points of the raw left camera's frame -> (..., 2) pixels of the raw (distorted)
        left image; NaN for points not in front of the camera."""
        pts = np.asarray(points_raw, dtype=np.float64)
        flat = pts.reshape(-1, 3)
        uv = np.full((flat.shape[0], 2), np.nan)
        front = flat[:, 2] > 1e-6
        if front.any():
            cal = self.calibration
            proj, _ = cv2.projectPoints(flat[front].reshape(-1, 1, 3), np.zeros(3), np.zeros(3), cal.K1, cal.D1)
            uv[front] = proj.reshape(-1, 2)
        return uv.reshape(pts.shape[:-1] + (2,))


def rectify(calibration: StereoCalibration, width: int, height: int, field: str = "calib") -> Rectification:
    """The rectification of a raw ``width`` x ``height`` pair (see the module docstring)."""
    if calibration.image_size is not None and tuple(calibration.image_size) != (width, height):
        cw, ch = calibration.image_size
        raise CalibrationError(f"{field}: the calibration was made for {cw}x{ch} images, the pair is {width}x{height}")
    cal = calibration
    args = (cal.K1, cal.D1, cal.K2, cal.D2, (int(width), int(height)), cal.R, cal.T.reshape(3, 1))
    try:
        _, _, _, _, _, roi1, roi2 = cv2.stereoRectify(*args, flags=cv2.CALIB_ZERO_DISPARITY, alpha=1.0)
        R1, R2, P1, P2, _, _, _ = cv2.stereoRectify(*args, flags=cv2.CALIB_ZERO_DISPARITY, alpha=0.0)
    except cv2.error as exc:
        raise CalibrationError(f"{field}: OpenCV cannot rectify this calibration ({str(exc).strip()[-120:]})") from None
    valid = min(_area(roi1), _area(roi2)) / float(width * height)
    if not valid >= MIN_VALID_FRACTION:
        raise CalibrationError(f"{field}: rectified, only {100 * valid:.0f} % of the image would be valid "
                               f"(at least {100 * MIN_VALID_FRACTION:.0f} %): check D1/D2, R and T")
    if not (np.all(np.isfinite(P1)) and np.all(np.isfinite(P2)) and P1[0, 0] > 0):
        raise CalibrationError(f"{field}: the rectification of this calibration is degenerate")
    try:
        stereo = RectifiedStereo(P1, P2)
    except CalibrationError as exc:
        raise CalibrationError(f"{field}: the rectified pair is not usable: {exc}") from None
    maps = tuple(cv2.initUndistortRectifyMap(K, D, Rr, P, (int(width), int(height)), cv2.CV_16SC2)
                 for K, D, Rr, P in ((cal.K1, cal.D1, R1, P1), (cal.K2, cal.D2, R2, P2)))
    return Rectification(calibration=cal, size=(int(width), int(height)), R1=np.asarray(R1, dtype=np.float64),
                         stereo=stereo, valid_fraction=float(valid), maps=maps)


def _area(roi) -> float:
    x, y, w, h = (int(v) for v in roi)
    return float(max(w, 0) * max(h, 0))
