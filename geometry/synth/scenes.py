"""Synthetic stereo scenes in KITTI layout, rendered by vectorised ray casting (numpy only, no torch).

A scene is a textured ground plane at the camera height, a textured far wall, and 0 to
``max_objects`` cars (a few larger ``Van`` objects as distractors). A body (``synth_shapes``) is
a rounded hull with sloped, recessed front and rear and a ground clearance (the road is seen under
the car), a cabin with sloped windshield and rear window, four wheels in cut-out wheel arches; its
union is exactly the label's box. Paint is smooth (weak texture) and specular: a reflection of the
surroundings (Fresnel-weighted) and the sun's highlight, which depend on the camera, so the two
views of a car differ as real ones do; glass, tyres, trim and the arches are dark.
``SynthSettings(body="box")`` renders the previous world instead (each object two matte, strongly
textured boxes): the exact model of the dense alignment, for tests of that geometry.

Each camera casts one ray per pixel centre from its true centre ``C = -M^-1 p4``
(``P = [M | p4]``), so the left and right images are exactly the projections of one 3D scene
through KITTI's full P2 and P3 (P2's small translation included). Textures are functions of the
3D surface point, never of the pixel, so both views see the same texture at the same surface
point (the specular part is the only view-dependent term).

API (used by other packages' tests to make small datasets)::

    settings = SynthSettings(image_scale=0.5)          # defaults: 1242x375, KITTI's P2/P3
    frame = render_frame(np.random.default_rng(0), settings)
    frame.left, frame.right          # (H, W, 3) uint8 RGB
    frame.labels                     # list[KittiObject], label_2 lines of the left image
    frame.calib                      # KittiCalib (P0-P3, R0_rect = I, Tr_velo_to_cam, Tr_imu_to_velo)
    frame.left_buffers.depth_m       # (H, W) float32 per-pixel buffers, see ViewBuffers
    frame.depth_left                 # same as frame.left_buffers.depth_m

    scene = sample_scene(rng, settings)                 # or Scene.from_boxes(...) by hand
    frame = render_scene(scene, settings)
    hits = trace_rays(scene, settings, P, uv)           # arbitrary sub-pixel rays, float64

    generate_dataset(out, count, seed, val_fraction=0.5, progress=True, settings=None,
                     overwrite=False) -> dict   # writes the folder; returns the synth.json record

Layout written by :func:`generate_dataset` (KITTI object benchmark)::

    OUT/training/{image_2,image_3}/NNNNNN.png, OUT/training/{label_2,calib}/NNNNNN.txt,
    OUT/ImageSets/{train,val}.txt, OUT/synth.json (seed, count, settings, statistics)

Frame ``i`` of seed ``s`` is drawn from ``np.random.default_rng([s, i])``: it does not depend
on ``count``, and the same seed gives identical bytes.

Labelling rules (documented choices):

- ``bbox``: tight box of the object's visible pixel centres in the left image (x1 y1 x2 y2).
- ``truncated``: fraction of the object's own silhouette (its body rendered alone and sampled on
  a 48x48 grid over its projected 3D box) that falls outside the image, rounded up to 0.01 steps:
  an object whose own silhouette reaches the border while its 3D box crosses it has truncated
  >= 0.01, one whose box projects inside the image 0.
- ``occluded``: from the visible fraction of the object's own in-image pixels (rendered with and
  without the other objects): >= 0.95 -> 0, >= 0.5 -> 1, else 2.
- ``DontCare``: objects whose visible bbox is less than ``dontcare_min_height_px`` (25 px at
  full resolution, scaled with the image) high. Objects with no visible pixel get no line.
- location, dimensions, rotation_y are rounded to 0.01 (as KITTI writes them) *before* rendering,
  so the labels describe the rendered geometry exactly; alpha = ry - arctan2(x, z), rounded.
"""

from __future__ import annotations

import json
import multiprocessing
import os
import shutil
from concurrent.futures import ProcessPoolExecutor
from contextlib import ExitStack
from dataclasses import asdict, dataclass, field
from functools import partial
from pathlib import Path

import cv2
import numpy as np

from geometry.boxes3d import alpha_from_ry, corners_from_boxes, wrap_angle
from geometry.calib import KITTI_P2, KITTI_P3, KittiCalib, RectifiedStereo
from geometry.errors import GeometryError
from geometry.kitti.labels import KittiObject, write_labels
from geometry.shapes import check_shape
from geometry.synth.shapes import (CABIN_ROOF, PART_ARCH, PART_CABIN, PART_HULL, PART_WHEEL, TRIM_FACETS, BodyShapes,
                                     body_shapes, intersect_body)

FORMAT_VERSION = 2  # 2: car-shaped, specular bodies (1: two matte boxes per object)
BASE_WIDTH, BASE_HEIGHT = 1242, 375

# Object ids in the per-pixel buffers for what is not an object.
GROUND_ID = -1
WALL_ID = -2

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

# Unit vector towards the light, in rect (y down): from above, a little from the left and front.
_LIGHT_DIR = np.array([-0.35, -1.0, -0.45]) / np.linalg.norm([-0.35, -1.0, -0.45])
_AMBIENT = 0.38
# Car paints (RGB 0-1): white, silver, gray, black, red, blue, dark green, beige.
_PALETTE = np.array([[0.85, 0.85, 0.83], [0.66, 0.67, 0.70], [0.42, 0.43, 0.45], [0.12, 0.12, 0.13],
                     [0.62, 0.10, 0.09], [0.12, 0.22, 0.52], [0.14, 0.30, 0.20], [0.70, 0.63, 0.48]])
# Car statistics of KITTI's training labels (mean, std), metres; Vans are our own guess.
_CAR_HWL = (np.array([1.53, 1.63, 3.88]), np.array([0.14, 0.10, 0.43]))
_VAN_HWL = (np.array([2.20, 1.90, 5.10]), np.array([0.15, 0.10, 0.40]))


class SynthError(GeometryError):
    """Bad settings, a bad scene or an output folder that cannot be written."""


# ---------------------------------------------------------------------------------------------
# settings and scenes
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class SynthSettings:
    """Everything that shapes a dataset besides the seed (recorded in ``synth.json``).

    ``image_scale`` scales the 1242x375 image and KITTI's P2/P3 together (``diag(s, s, 1) P``), so
    small test datasets keep KITTI's field of view. Pixel thresholds are given at full resolution.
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
    def width(self) -> int:
        return int(round(BASE_WIDTH * self.image_scale))

    @property
    def height(self) -> int:
        return int(round(BASE_HEIGHT * self.image_scale))

    def _scaled(self, P: np.ndarray) -> np.ndarray:
        return np.diag([self.image_scale, self.image_scale, 1.0]) @ P

    @property
    def P2(self) -> np.ndarray:
        """(3, 4) float64 left projection matrix (KITTI's, scaled to the image)."""
        return self._scaled(KITTI_P2)

    @property
    def P3(self) -> np.ndarray:
        """(3, 4) float64 right projection matrix (KITTI's, scaled to the image)."""
        return self._scaled(KITTI_P3)

    @property
    def stereo(self) -> RectifiedStereo:
        return RectifiedStereo(self.P2, self.P3)

    def calib(self) -> KittiCalib:
        """The calib file's content: P0-P3, R0_rect = I, KITTI's Tr_velo_to_cam and Tr_imu_to_velo."""
        return KittiCalib(P0=self._scaled(_KITTI_P0), P1=self._scaled(_KITTI_P1), P2=self.P2, P3=self.P3,
                          R0_rect=np.eye(3), Tr_velo_to_cam=_TR_VELO_TO_CAM.copy(),
                          Tr_imu_to_velo=_TR_IMU_TO_VELO.copy())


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
    x_lim = np.minimum(settings.x_limit_m, 0.8 * z + 1.0)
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


# ---------------------------------------------------------------------------------------------
# procedural textures: functions of the 3D surface point
# ---------------------------------------------------------------------------------------------
_LATTICE_BITS = 10
_LATTICE_SIZE = 1 << _LATTICE_BITS  # lattice coordinates wrap with a bit mask
_LATTICE_MASK = _LATTICE_SIZE - 1
_M1 = np.uint64(0xFF51AFD7ED558CCD)
_M2 = np.uint64(0xC4CEB9FE1A85EC53)


def lattice_table() -> np.ndarray:
    """((T+1)*(T+1),) float32 random lattice values in [0, 1), T = 1024: a constant of the renderer.

    Built from a fixed seed for each render (a few ms) rather than kept as module state; the
    texture keys pick a different window of it for every surface. Row T and column T repeat row
    and column 0, so that a cell's four corners are ``i, i+1, i+T+1, i+T+2`` without wrapping.
    """
    base = np.random.default_rng(0x5EED).random((_LATTICE_SIZE, _LATTICE_SIZE), dtype=np.float32)
    return np.pad(base, ((0, 1), (0, 1)), mode="wrap").ravel()


def _mix64(h: np.ndarray) -> np.ndarray:
    """murmur3's 64-bit finaliser (wrapping uint64 arithmetic is intended)."""
    with np.errstate(over="ignore"):
        h = h ^ (h >> np.uint64(33))
        h = h * _M1
        h = h ^ (h >> np.uint64(33))
        h = h * _M2
        return h ^ (h >> np.uint64(33))


def _key_offsets(key: np.ndarray | int) -> tuple[np.ndarray, np.ndarray]:
    """Texture key(s) -> lattice offsets (ox, oy), int64, scalar or per point."""
    h = _mix64(np.asarray(key, dtype=np.int64).astype(np.uint64))
    return ((h & np.uint64(_LATTICE_MASK)).astype(np.int64),
            ((h >> np.uint64(32)) & np.uint64(_LATTICE_MASK)).astype(np.int64))


def _cell_value(table: np.ndarray, cells: np.ndarray, key: np.ndarray | int) -> np.ndarray:
    """(M, 2) int64 lattice cells -> (M,) float32 in [0, 1), a random value per cell and key."""
    ox, oy = _key_offsets(key)
    return table[((cells[:, 1] + oy) & _LATTICE_MASK) * (_LATTICE_SIZE + 1) + ((cells[:, 0] + ox) & _LATTICE_MASK)]


def _value_noise(table: np.ndarray, p: np.ndarray, key: np.ndarray | int) -> np.ndarray:
    """(M, 2) coordinates in lattice units -> (M,) float32 smooth (smoothstep-bilinear) value noise in [0, 1)."""
    cell = np.floor(p)
    f = (p - cell).astype(np.float32)
    s = f * f * (np.float32(3.0) - np.float32(2.0) * f)
    ox, oy = _key_offsets(key)
    idx = (((cell[:, 1].astype(np.int64) + oy) & _LATTICE_MASK) * (_LATTICE_SIZE + 1)
           + ((cell[:, 0].astype(np.int64) + ox) & _LATTICE_MASK))
    v00, v01 = table[idx], table[idx + 1]
    v10, v11 = table[idx + (_LATTICE_SIZE + 1)], table[idx + (_LATTICE_SIZE + 2)]
    sx, sy = s[:, 0], s[:, 1]
    a = v00 + (v01 - v00) * sx
    b = v10 + (v11 - v10) * sx
    return a + (b - a) * sy


def _fbm(table: np.ndarray, p: np.ndarray, key: np.ndarray | int, cell_sizes_m: tuple[float, ...]) -> np.ndarray:
    """Sum of value-noise octaves (cell sizes in metres), mean about 0.5, in [0, 1)."""
    total = np.zeros(p.shape[0], dtype=np.float32)
    weights = 0.0
    for octave, size in enumerate(cell_sizes_m):
        w = 1.0 / (octave + 1)
        total += w * _value_noise(table, p * (1.0 / size), np.asarray(key) + 7919 * octave)
        weights += w
    return total / weights


def _ground_albedo(table: np.ndarray, xz: np.ndarray, key: int) -> np.ndarray:
    """(M, 2) ground points (x, z) in rect -> (M, 3) RGB albedo: asphalt with lane markings."""
    tone = _fbm(table, xz, key, (0.25, 1.0, 4.0))
    grit = _cell_value(table, np.floor(xz * 10.0).astype(np.int64), key + 17)
    lum = 0.22 + 0.30 * tone + 0.10 * grit
    lane = (np.abs(np.abs(xz[:, 0]) - 1.9) < 0.08) & (np.mod(xz[:, 1], 9.0) < 4.0)
    lum = np.where(lane, 0.85, lum)
    return lum[:, None] * np.array([1.0, 0.97, 0.92], dtype=np.float32)


def _wall_albedo(table: np.ndarray, xy: np.ndarray, key: int) -> np.ndarray:
    """(M, 2) wall points (x, y) in rect -> (M, 3) RGB albedo: coloured blocks (buildings) + noise."""
    block = np.floor(xy * np.array([1 / 9.0, 1 / 7.0])).astype(np.int64)
    hue = np.stack([_cell_value(table, block, key + c) for c in range(3)], -1)
    detail = _fbm(table, xy, key + 5, (0.6, 1.5, 4.0))
    return np.clip(0.2 + 0.5 * hue * (0.3 + 1.4 * detail[:, None]), 0, 1).astype(np.float32)


# ---------------------------------------------------------------------------------------------
# ray casting
# ---------------------------------------------------------------------------------------------
def camera_centre(P: np.ndarray) -> np.ndarray:
    """(3, 4) projection matrix -> (3,) camera centre in rect: ``C = -M^-1 p4``."""
    return -np.linalg.solve(P[:, :3], P[:, 3])


def ray_directions(P: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """(M, 2) pixels -> (M, 3) directions ``M^-1 (u, v, 1)`` (z component 1: ``t`` is depth)."""
    uv1 = np.concatenate([uv, np.ones((uv.shape[0], 1))], axis=1)
    return uv1 @ np.linalg.inv(P[:, :3]).T


def backproject(P: np.ndarray, uv: np.ndarray, depth_m: np.ndarray) -> np.ndarray:
    """(M, 2) pixels of camera P and (M,) depths along its optical axis -> (M, 3) points in rect."""
    uv = np.asarray(uv, dtype=np.float64)
    check_shape(uv, ("M", 2), "uv")
    return camera_centre(P) + np.asarray(depth_m, dtype=np.float64)[:, None] * ray_directions(P, uv)


@dataclass
class RayHits:
    """What each of M rays hits first (float64).

    depth_m: (M,) distance along the camera's optical axis; object_id: (M,) int64, object index,
    ``GROUND_ID`` or ``WALL_ID``; part: (M,) the body part hit (``synth_shapes.PART_*``: 0 hull,
    1 cabin, 2 wheel, 3 wheel arch), -1 for ground and wall; face: (M,) the facet of that part
    (``synth_shapes``), -1 for ground and wall; xyz_in_rect: (M, 3); surface_xyz: (M, 3) hit point in
    the object frame (origin at the bottom centre, x heading, y down) for objects, in rect for ground
    and wall; normal: (M, 3) unit surface normal in rect, facing the ray's side.
    """

    depth_m: np.ndarray
    object_id: np.ndarray
    face: np.ndarray
    xyz_in_rect: np.ndarray
    surface_xyz: np.ndarray
    part: np.ndarray
    normal: np.ndarray
    pair_ray: np.ndarray = field(repr=False)     # (K,) rays of all (ray, object) hits, any depth
    pair_object: np.ndarray = field(repr=False)  # (K,)


def _cast(origin: np.ndarray, dirs: tuple[np.ndarray, np.ndarray, np.ndarray], pair_ray: np.ndarray,
          pair_obj: np.ndarray, shapes: BodyShapes, settings: SynthSettings) -> RayHits:
    """Cast M rays ``origin + t (dx, dy, dz)`` against ground, wall and the (ray, object) candidate pairs.

    ``dirs``: three (M,) float64 arrays, the direction components in rect (per component rather than
    (M, 3), which keeps every step a flat vector operation).
    """
    dx, dy, dz = dirs
    m = dx.size
    # background: ground plane y = camera height (rays going down), else the wall z = wall_distance
    with np.errstate(divide="ignore", invalid="ignore"):
        t_ground = np.where(dy > 1e-9, (settings.camera_height_m - origin[1]) / dy, np.inf)
    t_wall = (settings.wall_distance_m - origin[2]) / dz
    is_ground = t_ground < t_wall
    depth = np.where(is_ground, t_ground, t_wall)
    object_id = np.where(is_ground, GROUND_ID, WALL_ID).astype(np.int64)
    face = np.full(m, -1, dtype=np.int64)
    part = np.full(m, -1, dtype=np.int64)
    normal = np.zeros((m, 3))
    normal[:, 1] = np.where(is_ground, -1.0, 0.0)
    normal[:, 2] = np.where(is_ground, 0.0, -1.0)

    # each object's body in its own frame (rotation about y only: local = R^T (p - location)); the
    # pairs are grouped by object so that each group is one batch against one plane set
    order = np.argsort(pair_obj, kind="stable")
    pair_ray, pair_obj = pair_ray[order], pair_obj[order]
    k = pair_ray.size
    pair_t = np.full(k, np.inf)
    pair_part = np.full(k, -1, dtype=np.int64)
    pair_facet = np.zeros(k, dtype=np.int64)
    pair_local = np.zeros((k, 3))
    pair_normal = np.zeros((k, 3))
    bounds = np.searchsorted(pair_obj, np.arange(shapes.cos.size + 1))
    for j in np.flatnonzero(np.diff(bounds)):  # one batch per object: its own plane set
        sl = slice(bounds[j], bounds[j + 1])
        r = pair_ray[sl]
        c, s = shapes.cos[j], shapes.sin[j]
        rel = origin - shapes.location[j]
        o_loc = np.array([c * rel[0] - s * rel[2], rel[1], s * rel[0] + c * rel[2]])
        d_loc = np.stack([c * dx[r] - s * dz[r], dy[r], s * dx[r] + c * dz[r]], -1)
        hits = intersect_body(shapes, int(j), o_loc, d_loc)
        pair_t[sl] = hits.t
        pair_part[sl] = hits.part
        pair_facet[sl] = hits.facet
        pair_normal[sl] = hits.normal
        with np.errstate(invalid="ignore"):
            pair_local[sl] = o_loc + np.where(np.isfinite(hits.t), hits.t, 0.0)[:, None] * d_loc
    hit_idx = np.flatnonzero(np.isfinite(pair_t))
    hr = pair_ray[hit_idx]
    pair_object = pair_obj[hit_idx]
    surface_local = np.zeros((m, 3))
    if hit_idx.size:
        order = np.lexsort((pair_t[hit_idx], hr))
        sorted_ray = hr[order]
        first = np.ones(order.size, dtype=bool)
        first[1:] = sorted_ray[1:] != sorted_ray[:-1]
        win = hit_idx[order[first]]          # nearest pair per ray
        win_ray = pair_ray[win]
        closer = pair_t[win] < depth[win_ray]
        win, win_ray = win[closer], win_ray[closer]
        depth[win_ray] = pair_t[win]
        oid = pair_obj[win]
        object_id[win_ray] = oid
        part[win_ray] = pair_part[win]
        face[win_ray] = pair_facet[win]
        surface_local[win_ray] = pair_local[win]
        normal[win_ray] = _rotate(pair_normal[win], shapes.cos[oid], shapes.sin[oid])
    xyz = np.stack([origin[0] + depth * dx, origin[1] + depth * dy, origin[2] + depth * dz], -1)
    surface = np.where((object_id >= 0)[:, None], surface_local, xyz)
    return RayHits(depth_m=depth, object_id=object_id, face=face, xyz_in_rect=xyz, surface_xyz=surface,
                   part=part, normal=normal, pair_ray=hr, pair_object=pair_object)


def _shapes(scene: Scene, body: str = "car") -> BodyShapes:
    return body_shapes(scene.types, scene.dimensions, scene.location, scene.rotation_y, body)


def _components(dirs: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    return (np.ascontiguousarray(dirs[:, 0]), np.ascontiguousarray(dirs[:, 1]), np.ascontiguousarray(dirs[:, 2]))


def _grid_directions(P: np.ndarray, width: int, height: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Directions ``M^-1 (u, v, 1)`` of every pixel centre, row-major, as three (H*W,) arrays."""
    m_inv = np.linalg.inv(P[:, :3])
    u = np.arange(width, dtype=np.float64)[None, :]
    v = np.arange(height, dtype=np.float64)[:, None]
    return tuple((m_inv[k, 0] * u + m_inv[k, 1] * v + m_inv[k, 2]).ravel() for k in range(3))


def _rotate(v: np.ndarray, c: np.ndarray, s: np.ndarray) -> np.ndarray:
    """Object frame -> rect rotation of (M, 3) vectors."""
    return np.stack([c * v[:, 0] + s * v[:, 2], v[:, 1], -s * v[:, 0] + c * v[:, 2]], -1)


def trace_rays(scene: Scene, settings: SynthSettings, P: np.ndarray, uv: np.ndarray) -> RayHits:
    """Cast rays of camera ``P`` ((3, 4), e.g. ``settings.P3``) through (M, 2) sub-pixel points.

    Tests every ray against every object (fine for a few thousand rays); the renderer itself only
    tests the pixels inside each object's projected 3D box.
    """
    uv = np.asarray(uv, dtype=np.float64)
    check_shape(uv, ("M", 2), "uv")
    n = scene.num_objects
    pair_ray = np.repeat(np.arange(uv.shape[0]), n)
    pair_obj = np.tile(np.arange(n), uv.shape[0])
    return _cast(camera_centre(P), _components(ray_directions(P, uv)), pair_ray, pair_obj,
                 _shapes(scene, settings.body), settings)


def _object_corners(scene: Scene) -> np.ndarray:
    """(N, 8, 3) corners of the objects' 3D boxes (every body lies inside its box)."""
    return corners_from_boxes(scene.location, scene.dimensions, scene.rotation_y)


def _project_rects(P: np.ndarray, corners: np.ndarray, width: int, height: int) -> np.ndarray:
    """(B, 8, 3) corners -> (B, 4) int64 pixel rectangles u0 v0 u1 v1 (inclusive, clipped; empty if u1 < u0)."""
    uvw = corners @ P[:, :3].T + P[:, 3]
    depth_ok = np.all(uvw[..., 2] > 1e-3, axis=1)
    uv = uvw[..., :2] / np.where(uvw[..., 2:3] > 1e-3, uvw[..., 2:3], 1.0)
    lo = np.floor(uv.min(axis=1))
    hi = np.ceil(uv.max(axis=1))
    # a box reaching behind the camera may cover any pixel
    lo = np.where(depth_ok[:, None], lo, 0)
    hi = np.where(depth_ok[:, None], hi, [width - 1, height - 1])
    lo = np.maximum(lo, 0)
    hi = np.minimum(hi, [width - 1, height - 1])
    return np.concatenate([lo, hi], axis=1).astype(np.int64)


def _rect_pairs(rects: np.ndarray, width: int) -> tuple[np.ndarray, np.ndarray]:
    """(N, 4) inclusive pixel rectangles -> (K,) flat pixel index and (K,) object index of every pixel in each."""
    w = np.maximum(rects[:, 2] - rects[:, 0] + 1, 0)
    h = np.maximum(rects[:, 3] - rects[:, 1] + 1, 0)
    n = w * h
    box = np.repeat(np.arange(rects.shape[0]), n)
    start = np.cumsum(n) - n
    k = np.arange(n.sum()) - start[box]
    u = rects[box, 0] + k % np.maximum(w[box], 1)
    v = rects[box, 1] + k // np.maximum(w[box], 1)
    return v * width + u, box


# ---------------------------------------------------------------------------------------------
# rendering
# ---------------------------------------------------------------------------------------------
@dataclass
class ViewBuffers:
    """Per-pixel truth of one rendered view (pixel centres at integer coordinates).

    depth_m: (H, W) float32, depth along this camera's optical axis from its centre, metres;
    object_id: (H, W) int16, index into the scene's objects, ``GROUND_ID`` (-1) or ``WALL_ID`` (-2);
    face: (H, W) int8, ``2 * axis + (normal > 0)`` of the object face hit, -1 elsewhere;
    surface_xyz: (H, W, 3) float32, the hit point in the object frame (objects) or rect (ground, wall);
    xyz_in_rect: (H, W, 3) float32, the hit point in rect.
    """

    depth_m: np.ndarray
    object_id: np.ndarray
    face: np.ndarray
    surface_xyz: np.ndarray
    xyz_in_rect: np.ndarray


@dataclass
class Frame:
    """One rendered stereo pair with its labels and per-pixel truth.

    left, right: (H, W, 3) uint8 RGB; labels: label_2 lines (left image); label_object: (L,) int64,
    the scene object of each label line; visible_fraction, truncation: (N,) per scene object
    (truncation 1 and visible fraction 0 for objects outside the image); calib: what the calib file
    holds; stereo: the RectifiedStereo of P2/P3.
    """

    left: np.ndarray
    right: np.ndarray
    labels: list[KittiObject]
    label_object: np.ndarray
    calib: KittiCalib
    scene: Scene
    left_buffers: ViewBuffers
    right_buffers: ViewBuffers
    visible_fraction: np.ndarray
    truncation: np.ndarray

    @property
    def stereo(self) -> RectifiedStereo:
        return self.calib.stereo

    @property
    def depth_left(self) -> np.ndarray:
        return self.left_buffers.depth_m

    @property
    def depth_right(self) -> np.ndarray:
        return self.right_buffers.depth_m


def _ground_shadow(scene: Scene, xz: np.ndarray, reach_m: float = 2.0) -> np.ndarray:
    """(G, 2) ground points (x, z) -> (G,) float32 darkening in (0, 1] under and around the objects.

    A soft contact shadow, a function of the ground point only (so both views agree): 0.4 under a
    footprint, fading with the distance to it over ~0.5 m.
    """
    n = scene.num_objects
    out = np.ones(xz.shape[0], dtype=np.float32)
    if n == 0 or xz.shape[0] == 0:
        return out
    half_l, half_w = scene.dimensions[:, 2] / 2, scene.dimensions[:, 1] / 2
    radius = np.hypot(half_l, half_w) + reach_m
    # (ground point, object) pairs within reach, by a cheap box test first
    near = ((np.abs(xz[:, 0:1] - scene.location[None, :, 0]) < radius)
            & (np.abs(xz[:, 1:2] - scene.location[None, :, 2]) < radius))
    gi, oi = np.nonzero(near)
    if gi.size == 0:
        return out
    dx = xz[gi, 0] - scene.location[oi, 0]
    dz = xz[gi, 1] - scene.location[oi, 2]
    c, s = np.cos(scene.rotation_y[oi]), np.sin(scene.rotation_y[oi])
    lx, lz = c * dx - s * dz, s * dx + c * dz  # object frame
    dist = np.hypot(np.maximum(np.abs(lx) - half_l[oi], 0.0), np.maximum(np.abs(lz) - half_w[oi], 0.0))
    log_factor = np.log1p(-0.6 * np.exp(-dist / 0.5))
    return np.exp(np.bincount(gi, weights=log_factor, minlength=xz.shape[0])).astype(np.float32)


def _environment(table: np.ndarray, r: np.ndarray, key: int) -> np.ndarray:
    """(M, 3) unit reflected directions (rect, y down) -> (M,) float32 radiance of the surroundings
    at infinity: bright sky above, a band of buildings at the horizon, dark road below."""
    up = -r[:, 1]
    azimuth = np.arctan2(r[:, 0], r[:, 2])
    blocks = _value_noise(table, np.stack([azimuth * 9.0, np.clip(up, -1, 1) * 14.0], -1), key + 29)
    skyline = 0.18 + 0.55 * blocks
    sky = 0.65 + 0.3 * np.clip(up, 0.0, 1.0)
    ground = 0.10 + 0.05 * blocks
    s_up = np.clip((up + 0.02) / 0.12, 0.0, 1.0)
    s_sky = np.clip((up - 0.12) / 0.2, 0.0, 1.0)
    return (ground + s_up * (skyline + s_sky * (sky - skyline) - ground)).astype(np.float32)


def _object_albedo(scene: Scene, hits: RayHits, om: np.ndarray, table: np.ndarray, shapes: BodyShapes
                   ) -> tuple[np.ndarray, np.ndarray]:
    """(K,) object rays -> (K, 3) float32 albedo and (K,) float32 reflectivity at normal incidence."""
    oid = hits.object_id[om]
    part = hits.part[om]
    facet = hits.face[om]
    p = hits.surface_xyz[om]
    c, s = np.cos(scene.rotation_y[oid]), np.sin(scene.rotation_y[oid])
    n_rect = hits.normal[om]
    n_obj = np.stack([c * n_rect[:, 0] - s * n_rect[:, 2], n_rect[:, 1], s * n_rect[:, 0] + c * n_rect[:, 2]], -1)
    axis = np.abs(n_obj).argmax(axis=1)
    # texture on the two object-frame coordinates across the surface's dominant normal
    uv_face = np.stack([np.where(axis == 0, p[:, 1], p[:, 0]), np.where(axis == 2, p[:, 1], p[:, 2])], -1)
    key = scene.texture_key[oid] * 13 + 64 * part + facet
    tex = _fbm(table, uv_face, key, (0.04, 0.12, 0.5))[:, None]
    paint = scene.colour_rgb[oid].astype(np.float32)
    if shapes.style == "box":
        # the box world: matte, strongly textured faces (the dense alignment's exact model)
        return np.clip(paint * (0.5 + tex) + 0.25 * (tex - 0.5), 0, 1), np.zeros(om.size, dtype=np.float32)
    # paint is smooth: a faint texture (dirt, panel lines) rather than a pattern
    albedo = np.clip(paint * (0.8 + 0.4 * tex) + 0.10 * (tex - 0.5), 0, 1)
    reflect = np.full(om.size, 0.07, dtype=np.float32)
    trim = (part == PART_HULL) & np.isin(facet, TRIM_FACETS)
    albedo = np.where(trim[:, None], 0.07 + 0.10 * tex, albedo)
    reflect[trim] = 0.03
    glass = (part == PART_CABIN) & (facet != CABIN_ROOF)
    albedo = np.where(glass[:, None], 0.05 + 0.08 * tex + 0.05 * paint, albedo)
    reflect[glass] = 0.16
    r = shapes.wheel_r[oid]
    axle_x = np.where(p[:, 0] > 0, shapes.wheel_x[oid, 0], shapes.wheel_x[oid, 2])
    rim = (part == PART_WHEEL) & (facet == 1) & (np.hypot(p[:, 0] - axle_x, p[:, 1] + r) < 0.62 * r)
    tyre = (part == PART_WHEEL) & ~rim
    albedo = np.where(tyre[:, None], 0.05 + 0.07 * tex, albedo)
    albedo = np.where(rim[:, None], 0.45 + 0.3 * tex, albedo)
    reflect[tyre] = 0.02
    reflect[rim] = 0.10
    arch = part == PART_ARCH
    albedo = np.where(arch[:, None], 0.03 + 0.05 * tex, albedo)
    reflect[arch] = 0.0
    return albedo.astype(np.float32), reflect


def _shade(scene: Scene, hits: RayHits, table: np.ndarray, camera: np.ndarray, shapes: BodyShapes) -> np.ndarray:
    """(M, 3) float32 linear RGB in [0, 1] of the hit points (``table``: :func:`lattice_table`).

    Objects get Lambert shading from their per-pixel normal plus a specular part that depends on the
    camera (``camera``: its centre in rect): a reflection of the surroundings weighted by Schlick's
    Fresnel term, and the sun's highlight. The two views therefore differ on cars, as real ones do.
    """
    m = hits.depth_m.size
    rgb = np.zeros((m, 3), dtype=np.float32)
    xyz = hits.xyz_in_rect
    g = np.flatnonzero(hits.object_id == GROUND_ID)
    ground_xz = np.stack([xyz[g, 0], xyz[g, 2]], -1)
    rgb[g] = _ground_albedo(table, ground_xz, scene.ground_key) * (0.95 * _ground_shadow(scene, ground_xz))[:, None]
    wl = np.flatnonzero(hits.object_id == WALL_ID)
    rgb[wl] = _wall_albedo(table, np.stack([xyz[wl, 0], xyz[wl, 1]], -1), scene.wall_key) * 0.85
    om = np.flatnonzero(hits.object_id >= 0)
    if om.size:
        albedo, f0 = _object_albedo(scene, hits, om, table, shapes)
        n = hits.normal[om]
        diffuse = _AMBIENT + (1.0 - _AMBIENT) * np.clip(n @ _LIGHT_DIR, 0.0, None)
        view = camera[None, :] - xyz[om]
        view /= np.linalg.norm(view, axis=1, keepdims=True)
        cos_v = np.clip(np.einsum("ij,ij->i", n, view), 0.0, 1.0)
        refl = 2.0 * cos_v[:, None] * n - view
        fresnel = f0 + (1.0 - f0) * (1.0 - cos_v) ** 5 * (f0 > 0)
        sun = np.clip(refl @ _LIGHT_DIR, 0.0, None) ** 48
        spec = fresnel * (_environment(table, refl, scene.wall_key) + 2.0 * sun)
        rgb[om] = np.clip(albedo * diffuse[:, None].astype(np.float32) + spec[:, None].astype(np.float32), 0, 1)
    return rgb


def _to_uint8(rgb: np.ndarray, gain: float, sigma: float, rng: np.random.Generator) -> np.ndarray:
    img = rgb * (255.0 * gain)
    if sigma > 0:
        img = img + sigma * rng.standard_normal(img.shape, dtype=np.float32)
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)


def _render_view(scene: Scene, shapes: BodyShapes, settings: SynthSettings, P: np.ndarray) -> RayHits:
    w, h = settings.width, settings.height
    rects = _project_rects(P, _object_corners(scene), w, h)
    pair_ray, pair_obj = _rect_pairs(rects, w)
    return _cast(camera_centre(P), _grid_directions(P, w, h), pair_ray, pair_obj, shapes, settings)


def _buffers(hits: RayHits, w: int, h: int) -> ViewBuffers:
    return ViewBuffers(depth_m=hits.depth_m.reshape(h, w).astype(np.float32),
                       object_id=hits.object_id.reshape(h, w).astype(np.int16),
                       face=hits.face.reshape(h, w).astype(np.int8),
                       surface_xyz=hits.surface_xyz.reshape(h, w, 3).astype(np.float32),
                       xyz_in_rect=hits.xyz_in_rect.reshape(h, w, 3).astype(np.float32))


def _truncation(scene: Scene, shapes: BodyShapes, settings: SynthSettings, own_border: np.ndarray) -> np.ndarray:
    """(N,) fraction of each object's own silhouette outside the left image (1 if wholly outside),
    rounded up to 0.01 steps. ``own_border``: (N,) bool, the object's own pixels touch the border."""
    n = scene.num_objects
    if n == 0:
        return np.zeros(0)
    w, h, g = settings.width, settings.height, settings.truncation_grid
    P = settings.P2
    corners = corners_from_boxes(scene.location, scene.dimensions, scene.rotation_y)
    uvw = corners @ P[:, :3].T + P[:, 3]
    uv = uvw[..., :2] / uvw[..., 2:3]
    lo, hi = uv.min(axis=1), uv.max(axis=1)  # (N, 2)
    frac = (np.arange(g) + 0.5) / g
    gu, gv = np.meshgrid(frac, frac)
    samples = lo[:, None, :] + (hi - lo)[:, None, :] * np.stack([gu.ravel(), gv.ravel()], -1)[None]
    samples = samples.reshape(-1, 2)  # (N*g*g, 2)
    ray_obj = np.repeat(np.arange(n), g * g)
    hits = _cast(camera_centre(P), _components(ray_directions(P, samples)), np.arange(samples.shape[0]), ray_obj,
                 shapes, settings)
    on_object = np.zeros(samples.shape[0], dtype=bool)
    on_object[hits.pair_ray] = True
    inside = ((samples[:, 0] >= -0.5) & (samples[:, 0] <= w - 0.5)
              & (samples[:, 1] >= -0.5) & (samples[:, 1] <= h - 0.5))
    total = np.bincount(ray_obj[on_object], minlength=n)
    kept = np.bincount(ray_obj[on_object & inside], minlength=n)
    frac_out = np.where(total > 0, 1.0 - kept / np.maximum(total, 1), 1.0)
    # a silhouette that reaches the border row or column and whose 3D box crosses the border is cut,
    # however thin the sliver the sampling grid saw (then at least 0.01, as written with 2 decimals)
    box_out = ((uv[..., 0] < -0.5) | (uv[..., 0] > w - 0.5) | (uv[..., 1] < -0.5) | (uv[..., 1] > h - 0.5)).any(axis=1)
    cut = (frac_out > 0) | (own_border & box_out)
    return np.where(cut, np.maximum(np.ceil(frac_out * 100.0 - 1e-9) / 100.0, 0.01), 0.0)


def _own_touches_border(scene: Scene, hits: RayHits, settings: SynthSettings) -> np.ndarray:
    """(N,) bool: some pixel of the object's own silhouette (whatever is in front) is on the border."""
    w, h = settings.width, settings.height
    u, v = hits.pair_ray % w, hits.pair_ray // w
    edge = (u == 0) | (u == w - 1) | (v == 0) | (v == h - 1)
    return np.bincount(hits.pair_object[edge], minlength=scene.num_objects) > 0


def _labels(scene: Scene, hits: RayHits, truncation: np.ndarray, settings: SynthSettings
            ) -> tuple[list[KittiObject], np.ndarray, np.ndarray]:
    n = scene.num_objects
    w = settings.width
    # own pixels: every (pixel, object) the object's body covers, whatever is in front
    own_mask = np.zeros((n, hits.depth_m.size), dtype=bool)
    own_mask[hits.pair_object, hits.pair_ray] = True
    own = own_mask.sum(axis=1)
    pix = np.flatnonzero(hits.object_id >= 0)
    oid = hits.object_id[pix]
    visible = np.bincount(oid, minlength=n)
    vis_frac = np.where(own > 0, visible / np.maximum(own, 1), 0.0)
    # tight box of the visible pixels: which columns / rows each object occupies
    cols = np.zeros((n, w), dtype=bool)
    rows = np.zeros((n, settings.height), dtype=bool)
    cols[oid, pix % w] = True
    rows[oid, pix // w] = True
    x1, x2 = cols.argmax(axis=1), w - 1 - cols[:, ::-1].argmax(axis=1)
    y1, y2 = rows.argmax(axis=1), settings.height - 1 - rows[:, ::-1].argmax(axis=1)
    t0, t1 = settings.occlusion_visible_thresholds
    occlusion = np.where(vis_frac >= t0, 0, np.where(vis_frac >= t1, 1, 2))
    min_h = settings.dontcare_min_height_px * settings.image_scale
    alpha = np.round(alpha_from_ry(scene.rotation_y, scene.location[:, 0], scene.location[:, 2]), 2)
    labels: list[KittiObject] = []
    label_object = np.flatnonzero(visible > 0)
    for i in label_object:  # one KittiObject per labelled object: building the text records
        bbox = (float(x1[i]), float(y1[i]), float(x2[i]), float(y2[i]))
        if y2[i] - y1[i] < min_h:
            labels.append(KittiObject("DontCare", -1.0, -1, -10.0, bbox, (-1.0, -1.0, -1.0),
                                      (-1000.0, -1000.0, -1000.0), -10.0))
        else:
            labels.append(KittiObject(
                str(scene.types[i]), float(truncation[i]), int(occlusion[i]), float(alpha[i]), bbox,
                tuple(float(x) for x in scene.dimensions[i]), tuple(float(x) for x in scene.location[i]),
                float(scene.rotation_y[i])))
    return labels, label_object, vis_frac


def _check_scene(scene: Scene, settings: SynthSettings) -> None:
    """Objects must be finite, positive in size, and wholly in front of both cameras."""
    n = scene.num_objects
    for name, arr, shape in (("location", scene.location, (n, 3)), ("dimensions", scene.dimensions, (n, 3)),
                             ("rotation_y", scene.rotation_y, (n,)), ("colour_rgb", scene.colour_rgb, (n, 3)),
                             ("texture_key", scene.texture_key, (n,)), ("types", scene.types, (n,))):
        if np.shape(arr) != shape:
            raise SynthError(f"scene.{name} has shape {np.shape(arr)}, expected {shape}")
    if not (np.all(np.isfinite(scene.location)) and np.all(np.isfinite(scene.dimensions))
            and np.all(np.isfinite(scene.rotation_y))):
        raise SynthError("scene objects must have finite locations, dimensions and yaws")
    if np.any(scene.dimensions <= 0):
        raise SynthError("scene objects must have positive dimensions")
    if n:
        corners = corners_from_boxes(scene.location, scene.dimensions, scene.rotation_y)
        for P in (settings.P2, settings.P3):
            if np.any(corners[..., 2] - camera_centre(P)[2] < 0.1):
                raise SynthError("every scene object must lie wholly in front of both cameras (depth >= 0.1 m)")


def render_scene(scene: Scene, settings: SynthSettings) -> Frame:
    """Render both views of ``scene``, its labels and its per-pixel buffers."""
    w, h = settings.width, settings.height
    _check_scene(scene, settings)
    shapes = _shapes(scene, settings.body)
    left_hits = _render_view(scene, shapes, settings, settings.P2)
    right_hits = _render_view(scene, shapes, settings, settings.P3)
    noise_rng = np.random.default_rng(scene.noise_seed)
    table = lattice_table()
    left = _to_uint8(_shade(scene, left_hits, table, camera_centre(settings.P2), shapes), scene.exposure, settings.noise_sigma,
                     noise_rng).reshape(h, w, 3)
    right = _to_uint8(_shade(scene, right_hits, table, camera_centre(settings.P3), shapes), scene.exposure * scene.right_gain, settings.noise_sigma,
                      noise_rng).reshape(h, w, 3)
    truncation = _truncation(scene, shapes, settings, _own_touches_border(scene, left_hits, settings))
    labels, label_object, vis_frac = _labels(scene, left_hits, truncation, settings)
    return Frame(left=left, right=right, labels=labels, label_object=label_object, calib=settings.calib(),
                 scene=scene, left_buffers=_buffers(left_hits, w, h), right_buffers=_buffers(right_hits, w, h),
                 visible_fraction=vis_frac, truncation=truncation)


def render_frame(rng: np.random.Generator, settings: SynthSettings | None = None) -> Frame:
    """Draw a scene from ``rng`` and render it."""
    settings = settings or SynthSettings()
    return render_scene(sample_scene(rng, settings), settings)


# ---------------------------------------------------------------------------------------------
# datasets
# ---------------------------------------------------------------------------------------------
_SUBDIRS = ("image_2", "image_3", "label_2", "calib")


def split_ids(count: int, seed: int, val_fraction: float) -> tuple[list[str], list[str]]:
    """Deterministic train/val split of frame ids ``000000..`` (both non-empty when possible)."""
    n_val = int(round(count * val_fraction))
    if count >= 2 and 0.0 < val_fraction < 1.0:
        n_val = min(max(n_val, 1), count - 1)
    perm = np.random.default_rng([seed, 0x5E11]).permutation(count)
    val = set(perm[:n_val].tolist())
    ids = [f"{i:06d}" for i in range(count)]
    return [f for i, f in enumerate(ids) if i not in val], [f for i, f in enumerate(ids) if i in val]


def _prepare_out(out: Path, overwrite: bool) -> None:
    if out.exists() and not out.is_dir():
        raise SynthError(f"{out} exists and is not a folder")
    if out.is_dir() and any(out.iterdir()):
        if not overwrite:
            raise SynthError(f"{out} is not empty (pass overwrite=True / --overwrite to replace a synth dataset)")
        if not (out / "synth.json").is_file():
            raise SynthError(f"{out} is not empty and holds no synth.json: refusing to overwrite it")
        for sub in ("training", "ImageSets"):
            if (out / sub).is_dir():
                shutil.rmtree(out / sub)
        (out / "synth.json").unlink()
    for sub in _SUBDIRS:
        (out / "training" / sub).mkdir(parents=True, exist_ok=True)
    (out / "ImageSets").mkdir(parents=True, exist_ok=True)


def write_frame(root: str | Path, frame_id: str, frame: Frame, png_compression: int = 1) -> None:
    """Write one frame's four files under ``root/training``."""
    t = Path(root) / "training"
    params = [cv2.IMWRITE_PNG_COMPRESSION, int(png_compression)]
    for sub, img in (("image_2", frame.left), ("image_3", frame.right)):
        if not cv2.imwrite(str(t / sub / f"{frame_id}.png"), np.ascontiguousarray(img[:, :, ::-1]), params):
            raise SynthError(f"cannot write {t / sub / frame_id}.png")
    write_labels(t / "label_2" / f"{frame_id}.txt", frame.labels)
    (t / "calib" / f"{frame_id}.txt").write_text(frame.calib.to_text())


def _render_and_write(out: Path, seed: int, index: int, settings: SynthSettings
                      ) -> tuple[list[KittiObject], int, bool]:
    """Frame ``index`` of the dataset ``seed``, rendered from its own generator and written:
    (its labels, its number of objects, whether the right image's brightness differs)."""
    frame = render_frame(np.random.default_rng([seed, index]), settings)
    write_frame(out, f"{index:06d}", frame, settings.png_compression)
    return frame.labels, frame.scene.num_objects, bool(frame.scene.right_gain != 1.0)


def generate_dataset(out: str | Path, count: int, seed: int = 0, val_fraction: float = 0.5,
                     progress: bool = True, settings: SynthSettings | None = None,
                     overwrite: bool = False, workers: int = 1) -> dict:
    """Render ``count`` frames into ``out`` (KITTI layout) and return the ``synth.json`` record.

    ``workers`` > 1 renders in that many processes (at most one per usable CPU and frame): frame i
    depends on (seed, i) alone, so the files are the same bytes whatever the number of workers.
    Raises :class:`SynthError` for a bad count/fraction/workers or a non-empty folder (unless
    ``overwrite`` and it is a synth dataset).
    """
    from tqdm import tqdm

    settings = settings or SynthSettings()
    if isinstance(count, bool) or not isinstance(count, (int, np.integer)) or count < 1:
        raise SynthError(f"count must be a positive integer, got {count!r}")
    if not (0.0 <= float(val_fraction) <= 1.0):
        raise SynthError(f"val_fraction must be in [0, 1], got {val_fraction}")
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise SynthError(f"seed must be a non-negative integer, got {seed!r}")
    if isinstance(workers, bool) or not isinstance(workers, (int, np.integer)) or workers < 1:
        raise SynthError(f"workers must be a positive integer, got {workers!r}")
    out = Path(out)
    _prepare_out(out, overwrite)
    train, val = split_ids(int(count), int(seed), float(val_fraction))
    record = {"generator": "stereo-rcnn synth", "format_version": FORMAT_VERSION, "seed": int(seed),
              "count": int(count), "val_fraction": float(val_fraction), "settings": asdict(settings),
              "image_size": [settings.width, settings.height], "train": len(train), "val": len(val),
              "complete": False}
    # written first, so that an interrupted run is still recognised (and replaced by --overwrite)
    (out / "synth.json").write_text(json.dumps(record, indent=2, sort_keys=True) + "\n")
    stats = {"Car": 0, "Van": 0, "DontCare": 0, "objects": 0, "frames_with_brightness_diff": 0,
             "truncated_labels": 0, "occluded_labels": 0}
    indices = range(int(count))
    render = partial(_render_and_write, out, int(seed), settings=settings)
    with ExitStack() as stack:
        if workers > 1:
            # no more processes than frames or usable CPUs (each holds a renderer's buffers); spawn,
            # not fork: the caller may hold threads (torch, OpenCV) that a fork would copy
            processes = min(int(workers), len(indices), len(os.sched_getaffinity(0)))
            spawn = multiprocessing.get_context("spawn")
            pool = stack.enter_context(ProcessPoolExecutor(processes, mp_context=spawn))
            results = pool.map(render, indices, chunksize=4)
        else:
            results = map(render, indices)
        for labels, num_objects, brightness_diff in tqdm(results, total=len(indices), desc="synth", unit="frame",
                                                        disable=not progress):
            stats["objects"] += num_objects
            stats["frames_with_brightness_diff"] += int(brightness_diff)
            for lab in labels:
                stats[lab.type] += 1
                if lab.type != "DontCare":
                    stats["truncated_labels"] += int(lab.truncated > 0)
                    stats["occluded_labels"] += int(lab.occluded > 0)
    (out / "ImageSets" / "train.txt").write_text("".join(f + "\n" for f in train))
    (out / "ImageSets" / "val.txt").write_text("".join(f + "\n" for f in val))
    record.update(complete=True, stats=stats)
    (out / "synth.json").write_text(json.dumps(record, indent=2, sort_keys=True) + "\n")
    return record
