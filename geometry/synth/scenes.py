"""Scenes of the synthetic world: the objects of one frame and its appearance parameters.

:func:`sample_scene` draws 0..``max_objects`` non-interpenetrating cars (a few larger vans) in front
of the camera; :meth:`Scene.from_boxes` builds one by hand. Locations, dimensions and yaws are
rounded to 0.01 (as KITTI writes them) *before* rendering, so the labels describe the rendered
geometry exactly.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from geometry.boxes3d import corners_from_boxes, wrap_angle
from geometry.shapes import check_shape
from geometry.synth.settings import SynthError, SynthSettings

# Car paints (RGB 0-1): white, silver, gray, black, red, blue, dark green, beige.
_PALETTE = np.array([[0.85, 0.85, 0.83], [0.66, 0.67, 0.70], [0.42, 0.43, 0.45], [0.12, 0.12, 0.13],
                     [0.62, 0.10, 0.09], [0.12, 0.22, 0.52], [0.14, 0.30, 0.20], [0.70, 0.63, 0.48]])
# Car statistics of KITTI's training labels (mean, std), metres; Vans are our own guess.
_CAR_HWL = (np.array([1.53, 1.63, 3.88]), np.array([0.14, 0.10, 0.43]))
_VAN_HWL = (np.array([2.20, 1.90, 5.10]), np.array([0.15, 0.10, 0.40]))


@dataclass(frozen=True)
class Scene:
    """N objects and the per-frame appearance parameters (all in ``rect``, metres, radians).

    types: (N,) str ``Car`` or ``Van``; location: (N, 3) bottom centre; dimensions: (N, 3) h w l;
    rotation_y: (N,); colour_rgb: (N, 3) paint in [0, 1]; texture_key: (N,) int64 keys of the
    procedural textures; ground_key, wall_key: texture keys; right_gain: brightness factor of the
    right image; noise_seed: seed of the sensor noise; exposure: brightness factor of both images.
    """

    types: np.ndarray
    location: np.ndarray
    dimensions: np.ndarray
    rotation_y: np.ndarray
    colour_rgb: np.ndarray
    texture_key: np.ndarray
    ground_key: int = 1
    wall_key: int = 2
    right_gain: float = 1.0
    noise_seed: int = 0
    exposure: float = 1.0

    @property
    def num_objects(self) -> int:
        return int(self.location.shape[0])

    @classmethod
    def from_boxes(cls, location: np.ndarray, dimensions: np.ndarray, rotation_y: np.ndarray,
                   types: list[str] | None = None, *, seed: int = 0, right_gain: float = 1.0) -> "Scene":
        """A hand-made scene: (N, 3) bottom centres, (N, 3) h w l, (N,) yaw; colours drawn from ``seed``."""
        location = np.asarray(location, dtype=np.float64).reshape(-1, 3)
        n = location.shape[0]
        dimensions = np.asarray(dimensions, dtype=np.float64)
        check_shape(dimensions, (n, 3), "dimensions")
        rotation_y = np.asarray(rotation_y, dtype=np.float64).reshape(n)
        rng = np.random.default_rng(seed)
        types_arr = np.array(types if types is not None else ["Car"] * n, dtype=object)
        if types_arr.shape != (n,) or not set(types_arr) <= {"Car", "Van"}:
            raise SynthError("types must be N names, each 'Car' or 'Van'")
        return cls(types=types_arr, location=location, dimensions=dimensions, rotation_y=rotation_y,
                   colour_rgb=_PALETTE[rng.integers(0, len(_PALETTE), n)],
                   texture_key=rng.integers(1, 2**40, n), ground_key=int(rng.integers(1, 2**40)),
                   wall_key=int(rng.integers(1, 2**40)), right_gain=right_gain,
                   noise_seed=int(rng.integers(0, 2**31)))


def _bev_overlaps(xz: np.ndarray, half_lw: np.ndarray, ry: np.ndarray) -> np.ndarray:
    """(K, 2) centres, (K, 2) half length/width, (K,) yaw -> (K, K) bool, rectangles overlap (SAT)."""
    c, s = np.cos(ry), np.sin(ry)
    axes = np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], 1)  # (K, 2, 2): heading, lateral in (x, z)
    cand = np.concatenate([np.broadcast_to(axes[:, None], (len(ry), len(ry), 2, 2)),
                           np.broadcast_to(axes[None, :], (len(ry), len(ry), 2, 2))], 2)  # (K, K, 4, 2)
    d = xz[None, :, :] - xz[:, None, :]  # (K, K, 2)
    dist = np.abs(np.einsum("ijad,ijd->ija", cand, d))
    # radius of rectangle k on axis a: hl |a . u_k| + hw |a . v_k|
    proj_i = np.abs(np.einsum("ijad,ibd->ijab", cand, axes))  # (K, K, 4, 2)
    proj_j = np.abs(np.einsum("ijad,jbd->ijab", cand, axes))
    rad_i = (proj_i * half_lw[:, None, None, :]).sum(-1)
    rad_j = (proj_j * half_lw[None, :, None, :]).sum(-1)
    separated = np.any(dist > rad_i + rad_j, axis=-1)
    return ~separated


def sample_scene(rng: np.random.Generator, settings: SynthSettings) -> Scene:
    """Draw a scene: 0..max_objects non-interpenetrating cars/vans in front of the camera."""
    n_target = int(rng.integers(0, settings.max_objects + 1))
    k = 3 * n_target + 6
    is_van = rng.random(k) < settings.van_probability
    mean = np.where(is_van[:, None], _VAN_HWL[0], _CAR_HWL[0])
    std = np.where(is_van[:, None], _VAN_HWL[1], _CAR_HWL[1])
    hwl = mean + std * np.clip(rng.standard_normal((k, 3)), -2.5, 2.5)
    z0, z1 = settings.z_range_m
    # slightly more near than far objects; x spread over the field of view plus a margin, so that
    # some objects are cut by the image border
    z = z0 + (z1 - z0) * rng.random(k) ** 1.4
    x_lim = np.minimum(settings.x_limit_m, settings.lateral_spread * z + 1.0)
    x = (2.0 * rng.random(k) - 1.0) * x_lim
    ry = rng.uniform(-np.pi, np.pi, k)
    y = np.full(k, settings.camera_height_m)
    loc = np.round(np.stack([x, y, z], -1), 2)
    hwl = np.round(hwl, 2)
    ry = np.round(wrap_angle(ry), 2)
    # 0.3 m of free space between objects; the first candidate wins a conflict
    overlap = _bev_overlaps(loc[:, [0, 2]], hwl[:, [2, 1]] / 2 + 0.15, ry)
    earlier = np.tril(overlap, -1)
    corners = corners_from_boxes(loc, hwl, ry)
    in_front = corners[:, :, 2].min(axis=1) > 1.5
    keep = np.flatnonzero(~earlier.any(axis=1) & in_front)
    # a conflict with a rejected earlier candidate also rejects: conservative, but loop-free
    keep = keep[:n_target]
    n = len(keep)
    return Scene(types=np.where(is_van[keep], "Van", "Car").astype(object), location=loc[keep],
                 dimensions=hwl[keep], rotation_y=ry[keep],
                 colour_rgb=np.clip(_PALETTE[rng.integers(0, len(_PALETTE), n)]
                                    + rng.normal(0, 0.03, (n, 3)), 0, 1),
                 texture_key=rng.integers(1, 2**40, n), ground_key=int(rng.integers(1, 2**40)),
                 wall_key=int(rng.integers(1, 2**40)),
                 right_gain=float(1.0 + rng.uniform(-1, 1) * settings.brightness_diff_max
                                  if rng.random() < settings.brightness_diff_probability else 1.0),
                 noise_seed=int(rng.integers(0, 2**31)), exposure=float(rng.uniform(0.85, 1.15)))
