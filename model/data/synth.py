"""Synthetic stereo scenes in KITTI layout, rendered by vectorised ray casting (numpy only, no torch).

A scene is a textured ground plane at the camera height, a textured far wall, and 0 to
``max_objects`` car-like objects (a body box with a narrower, shorter cabin on top; a few larger
``Van`` objects as distractors). Each camera casts one ray per pixel centre from its true centre
``C = -M^-1 p4`` (``P = [M | p4]``), so the left and right images are exactly the projections of
one 3D scene through KITTI's full P2 and P3 (P2's small translation included). Textures are
functions of the 3D surface point, never of the pixel, so both views see the same texture at the
same surface point.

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
- ``truncated``: fraction of the object's own silhouette (body and cabin, rendered alone and
  sampled on a 48x48 grid over its projected 3D box) that falls outside the image, rounded up to
  0.01 steps: an object whose silhouette crosses the border has truncated >= 0.01, one inside 0.
- ``occluded``: from the visible fraction of the object's own in-image pixels (rendered with and
  without the other objects): >= 0.95 -> 0, >= 0.5 -> 1, else 2.
- ``DontCare``: objects whose visible bbox is less than ``dontcare_min_height_px`` (25 px at
  full resolution, scaled with the image) high. Objects with no visible pixel get no line.
- location, dimensions, rotation_y are rounded to 0.01 (as KITTI writes them) *before* rendering,
  so the labels describe the rendered geometry exactly; alpha = ry - arctan2(x, z), rounded.
"""

from __future__ import annotations

import itertools
import json
import shutil
from dataclasses import asdict, dataclass, field
from pathlib import Path

import cv2
import numpy as np

from geometry.boxes3d import alpha_from_ry, corners_from_boxes, wrap_angle
from geometry.calib import KITTI_P2, KITTI_P3, KittiCalib, RectifiedStereo
from geometry.errors import GeometryError
from geometry.kitti_labels import KittiObject, write_labels
from geometry.shapes import check_shape

FORMAT_VERSION = 1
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

    def __post_init__(self) -> None:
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


@dataclass(frozen=True)
class _Boxes:
    """The part boxes of the objects (2 per object): B = 2N boxes."""

    centre: np.ndarray    # (B, 3) geometric centre in rect
    half: np.ndarray      # (B, 3) half extents along the object's x (length), y, z (width)
    cos: np.ndarray       # (B,) cos(ry) of the owning object
    sin: np.ndarray       # (B,)
    offset: np.ndarray    # (B, 3) box centre in the object frame (origin at the bottom centre)
    obj: np.ndarray       # (B,) owning object index
    part: np.ndarray      # (B,) 0 body / lower part, 1 cabin / hood


def _part_boxes(scene: Scene) -> _Boxes:
    n = scene.num_objects
    h, w, l = (scene.dimensions[:, k] for k in range(3))
    is_van = scene.types == "Van"
    zeros = np.zeros(n)
    # Car: body (lower 55 %, full size) + cabin (upper 45 %, 50 % long, 86 % wide, set back).
    # Van: box (full height, rear 78 %) + hood (lower 50 %, front 22 %). Both unions are exactly h w l.
    body_len = np.where(is_van, 0.78 * l, l)
    body_h = np.where(is_van, h, 0.55 * h)
    body_x = np.where(is_van, -0.11 * l, zeros)
    top_len = np.where(is_van, 0.22 * l, 0.5 * l)
    top_h = np.where(is_van, 0.5 * h, 0.45 * h)
    top_w = np.where(is_van, w, 0.86 * w)
    top_x = np.where(is_van, 0.39 * l, -0.06 * l)
    top_y = np.where(is_van, -0.25 * h, -(0.55 * h + 0.45 * h / 2))
    half = np.stack([np.stack([body_len / 2, body_h / 2, w / 2], -1),
                     np.stack([top_len / 2, top_h / 2, top_w / 2], -1)], 1).reshape(2 * n, 3)
    offset = np.stack([np.stack([body_x, -body_h / 2, zeros], -1),
                       np.stack([top_x, top_y, zeros], -1)], 1).reshape(2 * n, 3)
    obj = np.repeat(np.arange(n), 2)
    c, s = np.cos(scene.rotation_y)[obj], np.sin(scene.rotation_y)[obj]
    # object frame -> rect: x' = c x + s z, z' = -s x + c z (geometry.boxes3d.matrix_from_ry)
    centre = scene.location[obj] + np.stack([c * offset[:, 0] + s * offset[:, 2], offset[:, 1],
                                             -s * offset[:, 0] + c * offset[:, 2]], -1)
    return _Boxes(centre=centre, half=half, cos=c, sin=s, offset=offset, obj=obj,
                  part=np.tile([0, 1], n))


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
    ``GROUND_ID`` or ``WALL_ID``; face: (M,) int64, ``2 * axis + (normal > 0)`` in the object frame
    (axis 0 length, 1 height, 2 width), -1 for ground and wall; xyz_in_rect: (M, 3);
    surface_xyz: (M, 3) hit point in the object frame (origin at the bottom centre, x heading,
    y down) for objects, in rect for ground and wall; part: (M,) 0 body, 1 cabin/hood, -1 none.
    """

    depth_m: np.ndarray
    object_id: np.ndarray
    face: np.ndarray
    xyz_in_rect: np.ndarray
    surface_xyz: np.ndarray
    part: np.ndarray
    pair_ray: np.ndarray = field(repr=False)     # (K,) rays of all (ray, object) hits, any depth
    pair_object: np.ndarray = field(repr=False)  # (K,)


def _cast(origin: np.ndarray, dirs: tuple[np.ndarray, np.ndarray, np.ndarray], pair_ray: np.ndarray,
          pair_box: np.ndarray, boxes: _Boxes, settings: SynthSettings) -> RayHits:
    """Cast M rays ``origin + t (dx, dy, dz)`` against ground, wall and the (ray, box) candidate pairs.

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

    # slab test in each box's frame; rotation about y only: local = R^T p
    rel = origin[None, :] - boxes.centre  # (B, 3), per box, then gathered per pair
    ox_b = boxes.cos * rel[:, 0] - boxes.sin * rel[:, 2]
    oz_b = boxes.sin * rel[:, 0] + boxes.cos * rel[:, 2]
    c, s = boxes.cos[pair_box], boxes.sin[pair_box]
    rdx, rdy, rdz = dx[pair_ray], dy[pair_ray], dz[pair_ray]
    local_dirs = (c * rdx - s * rdz, rdy, s * rdx + c * rdz)
    local_origin = (ox_b[pair_box], rel[pair_box, 1], oz_b[pair_box])
    near, far = [], []
    for axis in range(3):  # three slabs
        d_ax = local_dirs[axis]
        inv = 1.0 / np.where(np.abs(d_ax) < 1e-12, 1e-12, d_ax)
        half = boxes.half[pair_box, axis]
        t1 = (-half - local_origin[axis]) * inv
        t2 = (half - local_origin[axis]) * inv
        near.append(np.minimum(t1, t2))
        far.append(np.maximum(t1, t2))
    t_near = np.maximum(np.maximum(near[0], near[1]), near[2])
    t_far = np.minimum(np.minimum(far[0], far[1]), far[2])
    hit_idx = np.flatnonzero((t_far >= t_near) & (t_near > 1e-6))
    hr = pair_ray[hit_idx]
    pair_object = boxes.obj[pair_box[hit_idx]]
    if hit_idx.size:
        order = np.lexsort((t_near[hit_idx], hr))
        sorted_ray = hr[order]
        first = np.ones(order.size, dtype=bool)
        first[1:] = sorted_ray[1:] != sorted_ray[:-1]
        win = hit_idx[order[first]]          # nearest pair per ray
        win_ray = pair_ray[win]
        closer = t_near[win] < depth[win_ray]
        win, win_ray = win[closer], win_ray[closer]
        depth[win_ray] = t_near[win]
        b = pair_box[win]
        object_id[win_ray] = boxes.obj[b]
        part[win_ray] = boxes.part[b]
        nx, ny, nz = near[0][win], near[1][win], near[2][win]
        axis = np.where((nx >= ny) & (nx >= nz), 0, np.where(ny >= nz, 1, 2))
        d_axis = np.choose(axis, [local_dirs[0][win], local_dirs[1][win], local_dirs[2][win]])
        face[win_ray] = 2 * axis + (d_axis < 0)  # the face entered looks back along the ray
    xyz = np.stack([origin[0] + depth * dx, origin[1] + depth * dy, origin[2] + depth * dz], -1)
    surface = xyz.copy()
    obj_rays = np.flatnonzero(object_id >= 0)
    if obj_rays.size:
        # object frame of the winning object: R^T (xyz - location)
        oid = object_id[obj_rays]
        co, so = boxes.cos[2 * oid], boxes.sin[2 * oid]
        rel = xyz[obj_rays] - (boxes.centre[2 * oid] - _rotate(boxes.offset[2 * oid], co, so))
        surface[obj_rays] = np.stack([co * rel[:, 0] - so * rel[:, 2], rel[:, 1],
                                      so * rel[:, 0] + co * rel[:, 2]], -1)
    return RayHits(depth_m=depth, object_id=object_id, face=face, xyz_in_rect=xyz, surface_xyz=surface,
                   part=part, pair_ray=hr, pair_object=pair_object)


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

    Tests every ray against every box (fine for a few thousand rays); the renderer itself only tests
    the pixels inside each box's projected rectangle.
    """
    uv = np.asarray(uv, dtype=np.float64)
    check_shape(uv, ("M", 2), "uv")
    boxes = _part_boxes(scene)
    nb = boxes.obj.size
    pair_ray = np.repeat(np.arange(uv.shape[0]), nb)
    pair_box = np.tile(np.arange(nb), uv.shape[0])
    return _cast(camera_centre(P), _components(ray_directions(P, uv)), pair_ray, pair_box, boxes, settings)


def _box_corners(boxes: _Boxes) -> np.ndarray:
    """(B, 8, 3) corners of the part boxes in rect."""
    signs = np.array(list(itertools.product((-1.0, 1.0), repeat=3)))  # (8, 3)
    local = boxes.half[:, None, :] * signs[None]
    c, s = boxes.cos[:, None], boxes.sin[:, None]
    return boxes.centre[:, None, :] + np.stack([c * local[..., 0] + s * local[..., 2], local[..., 1],
                                                -s * local[..., 0] + c * local[..., 2]], -1)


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
    """(B, 4) inclusive pixel rectangles -> (K,) flat pixel index and (K,) box index of every pixel in each."""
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


def _face_light(scene: Scene) -> np.ndarray:
    """(N, 6) float32 Lambert shading of each object face ``2 * axis + (normal > 0)``."""
    normals_obj = np.zeros((6, 3))
    normals_obj[np.arange(6), np.arange(6) // 2] = np.where(np.arange(6) % 2 == 1, 1.0, -1.0)
    c, s = np.cos(scene.rotation_y)[:, None], np.sin(scene.rotation_y)[:, None]
    n_y = np.broadcast_to(normals_obj[:, 1], (c.shape[0], 6))
    n_rect = np.stack([c * normals_obj[:, 0] + s * normals_obj[:, 2], n_y,
                       -s * normals_obj[:, 0] + c * normals_obj[:, 2]], -1)  # (N, 6, 3)
    return (_AMBIENT + (1.0 - _AMBIENT) * np.clip(n_rect @ _LIGHT_DIR, 0.0, None)).astype(np.float32)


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


def _shade(scene: Scene, hits: RayHits, table: np.ndarray) -> np.ndarray:
    """(M, 3) float32 linear RGB in [0, 1] of the hit points (``table``: :func:`lattice_table`)."""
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
        oid = hits.object_id[om]
        face = hits.face[om]
        axis = face // 2
        p = hits.surface_xyz[om]
        # texture on the face's own two coordinates, a different pattern per face
        uv_face = np.stack([np.where(axis == 0, p[:, 1], p[:, 0]), np.where(axis == 2, p[:, 1], p[:, 2])], -1)
        key = scene.texture_key[oid] * 13 + face
        tex = _fbm(table, uv_face, key, (0.04, 0.12, 0.5))[:, None]
        # multiplicative (paint) and additive (dirt) texture: dark paints need signal too
        albedo = np.clip(scene.colour_rgb[oid].astype(np.float32) * (0.5 + tex) + 0.25 * (tex - 0.5), 0, 1)
        # cabin windows (side faces of a car's cabin): dark glass, still textured
        glass = (scene.types == "Car")[oid] & (hits.part[om] == 1) & (axis != 1)
        albedo = np.where(glass[:, None], 0.10 + 0.25 * tex + 0.15 * albedo, albedo)
        rgb[om] = albedo * _face_light(scene)[oid, face][:, None]
    return rgb


def _to_uint8(rgb: np.ndarray, gain: float, sigma: float, rng: np.random.Generator) -> np.ndarray:
    img = rgb * (255.0 * gain)
    if sigma > 0:
        img = img + sigma * rng.standard_normal(img.shape, dtype=np.float32)
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)


def _render_view(scene: Scene, boxes: _Boxes, settings: SynthSettings, P: np.ndarray) -> RayHits:
    w, h = settings.width, settings.height
    rects = _project_rects(P, _box_corners(boxes), w, h)
    pair_ray, pair_box = _rect_pairs(rects, w)
    return _cast(camera_centre(P), _grid_directions(P, w, h), pair_ray, pair_box, boxes, settings)


def _buffers(hits: RayHits, w: int, h: int) -> ViewBuffers:
    return ViewBuffers(depth_m=hits.depth_m.reshape(h, w).astype(np.float32),
                       object_id=hits.object_id.reshape(h, w).astype(np.int16),
                       face=hits.face.reshape(h, w).astype(np.int8),
                       surface_xyz=hits.surface_xyz.reshape(h, w, 3).astype(np.float32),
                       xyz_in_rect=hits.xyz_in_rect.reshape(h, w, 3).astype(np.float32))


def _truncation(scene: Scene, boxes: _Boxes, settings: SynthSettings) -> np.ndarray:
    """(N,) fraction of each object's own silhouette outside the left image (1 if wholly outside),
    rounded up to 0.01 steps."""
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
    pair_ray = np.repeat(np.arange(samples.shape[0]), 2)
    pair_box = 2 * ray_obj[pair_ray] + np.tile([0, 1], samples.shape[0])
    hits = _cast(camera_centre(P), _components(ray_directions(P, samples)), pair_ray, pair_box, boxes, settings)
    on_object = np.zeros(samples.shape[0], dtype=bool)
    on_object[hits.pair_ray] = True
    inside = ((samples[:, 0] >= -0.5) & (samples[:, 0] <= w - 0.5)
              & (samples[:, 1] >= -0.5) & (samples[:, 1] <= h - 0.5))
    total = np.bincount(ray_obj[on_object], minlength=n)
    kept = np.bincount(ray_obj[on_object & inside], minlength=n)
    frac_out = np.where(total > 0, 1.0 - kept / np.maximum(total, 1), 1.0)
    # the silhouette's extremes are part-box corners: any corner outside means the object is cut,
    # however thin the sliver the sampling grid saw (then at least 0.01, as written with 2 decimals)
    part_uvw = _box_corners(boxes) @ P[:, :3].T + P[:, 3]
    part_uv = (part_uvw[..., :2] / part_uvw[..., 2:3]).reshape(n, -1, 2)
    cut = ((part_uv[..., 0] < -0.5) | (part_uv[..., 0] > w - 0.5)
           | (part_uv[..., 1] < -0.5) | (part_uv[..., 1] > h - 0.5)).any(axis=1)
    return np.where(cut, np.maximum(np.ceil(frac_out * 100.0 - 1e-9) / 100.0, 0.01), 0.0)


def _labels(scene: Scene, hits: RayHits, truncation: np.ndarray, settings: SynthSettings
            ) -> tuple[list[KittiObject], np.ndarray, np.ndarray]:
    n = scene.num_objects
    w = settings.width
    # own pixels: every (pixel, object) the object's boxes cover, whatever is in front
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
    boxes = _part_boxes(scene)
    left_hits = _render_view(scene, boxes, settings, settings.P2)
    right_hits = _render_view(scene, boxes, settings, settings.P3)
    noise_rng = np.random.default_rng(scene.noise_seed)
    table = lattice_table()
    left = _to_uint8(_shade(scene, left_hits, table), scene.exposure, settings.noise_sigma,
                     noise_rng).reshape(h, w, 3)
    right = _to_uint8(_shade(scene, right_hits, table), scene.exposure * scene.right_gain, settings.noise_sigma,
                      noise_rng).reshape(h, w, 3)
    truncation = _truncation(scene, boxes, settings)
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


def generate_dataset(out: str | Path, count: int, seed: int = 0, val_fraction: float = 0.5,
                     progress: bool = True, settings: SynthSettings | None = None,
                     overwrite: bool = False) -> dict:
    """Render ``count`` frames into ``out`` (KITTI layout) and return the ``synth.json`` record.

    Raises :class:`SynthError` for a bad count/fraction or a non-empty folder (unless ``overwrite``
    and it is a synth dataset).
    """
    from tqdm import tqdm

    settings = settings or SynthSettings()
    if isinstance(count, bool) or not isinstance(count, (int, np.integer)) or count < 1:
        raise SynthError(f"count must be a positive integer, got {count!r}")
    if not (0.0 <= float(val_fraction) <= 1.0):
        raise SynthError(f"val_fraction must be in [0, 1], got {val_fraction}")
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise SynthError(f"seed must be a non-negative integer, got {seed!r}")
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
    for i in tqdm(range(int(count)), desc="synth", unit="frame", disable=not progress):
        frame = render_frame(np.random.default_rng([int(seed), i]), settings)
        write_frame(out, f"{i:06d}", frame, settings.png_compression)
        stats["objects"] += frame.scene.num_objects
        stats["frames_with_brightness_diff"] += int(frame.scene.right_gain != 1.0)
        for lab in frame.labels:
            stats[lab.type] += 1
            if lab.type != "DontCare":
                stats["truncated_labels"] += int(lab.truncated > 0)
                stats["occluded_labels"] += int(lab.occluded > 0)
    (out / "ImageSets" / "train.txt").write_text("".join(f + "\n" for f in train))
    (out / "ImageSets" / "val.txt").write_text("".join(f + "\n" for f in val))
    record.update(complete=True, stats=stats)
    (out / "synth.json").write_text(json.dumps(record, indent=2, sort_keys=True) + "\n")
    return record
