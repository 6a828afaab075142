"""What shapes a synthetic dataset besides the seed: image size, cameras, scene ranges, noise.

The cameras are KITTI's P2/P3 (scaled with the image; the calib files also carry KITTI's P0/P1 and
extrinsics so that they read like KITTI's) or another rig (:mod:`geometry.synth.rig`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from geometry.calib import KITTI_P2, KITTI_P3, KittiCalib, RectifiedStereo
from geometry.errors import GeometryError
from geometry.synth.rig import StereoRig

BASE_WIDTH, BASE_HEIGHT = 1242, 375

# KITTI's P0/P1 and velodyne/IMU extrinsics of the same recordings, written to the calib files so
# that they look like KITTI's (P2/P3 are what the renderer uses).
_KITTI_P0 = np.array([[7.215377e02, 0.0, 6.095593e02, 0.0],
                      [0.0, 7.215377e02, 1.728540e02, 0.0],
                      [0.0, 0.0, 1.0, 0.0]])
_KITTI_P1 = np.array([[7.215377e02, 0.0, 6.095593e02, -3.875744e02],
                      [0.0, 7.215377e02, 1.728540e02, 0.0],
                      [0.0, 0.0, 1.0, 0.0]])
_TR_VELO_TO_CAM = np.array([[7.533745e-03, -9.999714e-01, -6.166020e-04, -4.069766e-03],
                            [1.480249e-02, 7.280733e-04, -9.998902e-01, -7.631618e-02],
                            [9.998621e-01, 7.523790e-03, 1.480755e-02, -2.717806e-01]])
_TR_IMU_TO_VELO = np.array([[9.999976e-01, 7.553071e-04, -2.035826e-03, -8.086759e-01],
                            [-7.854027e-04, 9.998898e-01, -1.482298e-02, 3.195559e-01],
                            [2.024406e-03, 1.482454e-02, 9.998881e-01, -7.997231e-01]])


class SynthError(GeometryError):
    """Bad settings, a bad scene or an output folder that cannot be written."""


@dataclass(frozen=True)
class SynthSettings:
    """Everything that shapes a dataset besides the seed (recorded in ``synth.json``).

    ``rig``: the stereo rig; None is KITTI's 1242x375 camera pair. ``image_scale`` scales the image
    and the intrinsics together (``diag(s, s, 1) P``), so that small test datasets keep the field of
    view. Pixel thresholds are given at full resolution.
    """

    image_scale: float = 1.0
    camera_height_m: float = 1.65
    max_objects: int = 10
    van_probability: float = 0.12
    x_limit_m: float = 20.0
    z_range_m: tuple[float, float] = (4.0, 60.0)
    wall_distance_m: float = 200.0
    brightness_diff_probability: float = 0.3
    brightness_diff_max: float = 0.08
    noise_sigma: float = 1.5
    dontcare_min_height_px: float = 25.0
    occlusion_visible_thresholds: tuple[float, float] = (0.95, 0.5)
    truncation_grid: int = 48
    png_compression: int = 1
    body: str = "car"
    rig: StereoRig | None = None

    def __post_init__(self) -> None:
        if self.body not in ("car", "box"):
            raise SynthError(f"body must be 'car' or 'box', got {self.body!r}")
        self._check_ranges()

    def _check_ranges(self) -> None:
        if not (0.05 <= self.image_scale <= 4.0):
            raise SynthError(f"image_scale must be in [0.05, 4], got {self.image_scale}")
        if not (0 <= self.max_objects <= 50):
            raise SynthError(f"max_objects must be in [0, 50], got {self.max_objects}")
        z0, z1 = self.z_range_m
        if not (1.0 <= z0 < z1 < self.wall_distance_m - 10):
            raise SynthError(f"z_range_m must satisfy 1 <= z0 < z1 < wall - 10, got {self.z_range_m}")

    @property
    def _rig(self) -> StereoRig | None:
        return None if self.rig is None else self.rig.scaled(self.image_scale)

    @property
    def width(self) -> int:
        return int(round(BASE_WIDTH * self.image_scale)) if self.rig is None else self._rig.width

    @property
    def height(self) -> int:
        return int(round(BASE_HEIGHT * self.image_scale)) if self.rig is None else self._rig.height

    @property
    def lateral_spread(self) -> float:
        """Objects are placed up to this times their depth (plus 1 m) to each side of the camera."""
        return 0.8 if self.rig is None else self.rig.lateral_spread

    def _scaled(self, P: np.ndarray) -> np.ndarray:
        return np.diag([self.image_scale, self.image_scale, 1.0]) @ P

    @property
    def P2(self) -> np.ndarray:
        """(3, 4) float64 left projection matrix (the rig's, scaled to the image)."""
        return self._scaled(KITTI_P2) if self.rig is None else self._rig.P2

    @property
    def P3(self) -> np.ndarray:
        """(3, 4) float64 right projection matrix (the rig's, scaled to the image)."""
        return self._scaled(KITTI_P3) if self.rig is None else self._rig.P3

    @property
    def stereo(self) -> RectifiedStereo:
        return RectifiedStereo(self.P2, self.P3)

    def calib(self) -> KittiCalib:
        """The calib file's content: P0-P3 (another rig's P0/P1 are its P2/P3), R0_rect = I, KITTI's
        Tr_velo_to_cam and Tr_imu_to_velo."""
        P0, P1 = (self._scaled(_KITTI_P0), self._scaled(_KITTI_P1)) if self.rig is None else (self.P2, self.P3)
        return KittiCalib(P0=P0, P1=P1, P2=self.P2, P3=self.P3,
                          R0_rect=np.eye(3), Tr_velo_to_cam=_TR_VELO_TO_CAM.copy(),
                          Tr_imu_to_velo=_TR_IMU_TO_VELO.copy())
