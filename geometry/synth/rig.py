"""Stereo rigs of the synthetic world: KITTI's (the default of :class:`SynthSettings`) or any other.

A :class:`StereoRig` is a rectified pair of level pinhole cameras: focal length ``focal_px``,
principal point at the image centre, the right camera ``baseline_m`` to the right of the left one,
which sits at the origin of the label frame (``P2 = K [I | 0]``, ``P3 = K [I | (-b, 0, 0)]``).
A :class:`RigRange` draws one rig per frame (a training set across cameras): image size from a
list, focal length and baseline uniformly from their ranges, the focal length kept to a horizontal
field of view that real lenses of that sensor have, and the camera height from its range.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from geometry.errors import GeometryError

# KITTI's horizontal half field of view (tan), the reference of the scene's lateral spread
_KITTI_TAN_HALF_FOV = 609.5593 / 721.5377
_KITTI_LATERAL_SPREAD = 0.8


class RigError(GeometryError):
    """A rig or a rig range that cannot be rendered."""


@dataclass(frozen=True)
class StereoRig:
    """A rectified pinhole stereo pair: image ``width`` x ``height`` px, ``focal_px``, ``baseline_m``."""

    width: int
    height: int
    focal_px: float
    baseline_m: float

    def __post_init__(self) -> None:
        if not (32 <= self.width <= 8192 and 32 <= self.height <= 8192):
            raise RigError(f"rig image size must be 32..8192 px per side, got {self.width}x{self.height}")
        if not (math.isfinite(self.focal_px) and 50.0 <= self.focal_px <= 20000.0):
            raise RigError(f"rig focal length must be in [50, 20000] px, got {self.focal_px}")
        if not (math.isfinite(self.baseline_m) and 0.01 <= self.baseline_m <= 5.0):
            raise RigError(f"rig baseline must be in [0.01, 5] m, got {self.baseline_m}")

    @property
    def K(self) -> np.ndarray:
        """(3, 3) intrinsics, principal point at the image centre (pixel centres at integers)."""
        return np.array([[self.focal_px, 0.0, (self.width - 1) / 2.0],
                         [0.0, self.focal_px, (self.height - 1) / 2.0],
                         [0.0, 0.0, 1.0]])

    @property
    def P2(self) -> np.ndarray:
        return np.hstack([self.K, np.zeros((3, 1))])

    @property
    def P3(self) -> np.ndarray:
        return np.hstack([self.K, self.K @ np.array([[-self.baseline_m], [0.0], [0.0]])])

    @property
    def lateral_spread(self) -> float:
        """Objects are placed up to this times their depth to each side: KITTI's spread, widened or
        narrowed with the field of view, so that a narrow lens does not see fewer cars than a wide one."""
        return _KITTI_LATERAL_SPREAD * ((self.width - 1) / 2.0 / self.focal_px) / _KITTI_TAN_HALF_FOV

    def scaled(self, scale: float) -> "StereoRig":
        """The same rig with its image and focal length scaled by ``scale``."""
        if scale == 1.0:
            return self
        return StereoRig(int(round(self.width * scale)), int(round(self.height * scale)),
                         self.focal_px * scale, self.baseline_m)


@dataclass(frozen=True)
class RigRange:
    """Rigs drawn per frame: ``sizes`` ((W, H) list), ``focal_px`` and ``baseline_m`` (lo, hi)
    ranges, ``camera_height_m`` (lo, hi). The focal length is drawn within ``focal_px`` and within
    the horizontal field of view ``hfov_deg`` for the drawn width (a 640 px sensor with a 1400 px
    lens is a telescope, not a driving rig); a size whose field-of-view window misses ``focal_px``
    is an error."""

    sizes: tuple[tuple[int, int], ...]
    focal_px: tuple[float, float]
    baseline_m: tuple[float, float]
    camera_height_m: tuple[float, float] = (1.65, 1.65)
    hfov_deg: tuple[float, float] = (45.0, 95.0)

    def __post_init__(self) -> None:
        if not self.sizes:
            raise RigError("a rig range needs at least one image size")
        for name, (lo, hi) in (("focal_px", self.focal_px), ("baseline_m", self.baseline_m),
                               ("camera_height_m", self.camera_height_m), ("hfov_deg", self.hfov_deg)):
            if not (math.isfinite(lo) and math.isfinite(hi) and 0 < lo <= hi):
                raise RigError(f"{name} must be a range 0 < lo <= hi, got ({lo}, {hi})")
        if not (0.3 <= self.camera_height_m[0] and self.camera_height_m[1] <= 5.0):
            raise RigError(f"camera height must lie in [0.3, 5] m, got {self.camera_height_m}")
        for w, h in self.sizes:
            lo, hi = self._focal_window(w)
            if lo > hi:
                raise RigError(f"no focal length in {self.focal_px} px gives a {w} px wide image a horizontal "
                               f"field of view in {self.hfov_deg} degrees")
            StereoRig(w, h, lo, self.baseline_m[0])  # checks the size and the ranges' ends
            StereoRig(w, h, hi, self.baseline_m[1])

    def _focal_window(self, width: int) -> tuple[float, float]:
        half = (width - 1) / 2.0
        f_wide = half / math.tan(math.radians(self.hfov_deg[1]) / 2.0)
        f_narrow = half / math.tan(math.radians(self.hfov_deg[0]) / 2.0)
        return max(self.focal_px[0], f_wide), min(self.focal_px[1], f_narrow)

    def draw(self, seed: int, index: int) -> tuple[StereoRig, float]:
        """Frame ``index``'s rig and camera height, from a stream of its own (``(seed, index)``):
        the scene drawn for the frame is the same whether or not the rig varies."""
        rng = np.random.default_rng([seed, index, 0x216])
        w, h = self.sizes[int(rng.integers(len(self.sizes)))]
        f_lo, f_hi = self._focal_window(w)
        focal = float(np.round(rng.uniform(f_lo, f_hi), 3))
        baseline = float(np.round(rng.uniform(*self.baseline_m), 4))
        height = float(np.round(rng.uniform(*self.camera_height_m), 3))
        return StereoRig(int(w), int(h), focal, baseline), height

    def record(self) -> dict:
        """The range as written to ``synth.json``."""
        return {"sizes": [list(s) for s in self.sizes], "focal_px": list(self.focal_px),
                "baseline_m": list(self.baseline_m), "camera_height_m": list(self.camera_height_m),
                "hfov_deg": list(self.hfov_deg)}
