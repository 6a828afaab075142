"""Procedural textures of the synthetic world: functions of the 3D surface point, never of the pixel.

Both views therefore see the same texture at the same surface point. The noise is value noise on
a fixed random lattice (:func:`lattice_table`), each surface picking its own window by a hashed key.
"""

from __future__ import annotations

import numpy as np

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


def fbm(table: np.ndarray, p: np.ndarray, key: np.ndarray | int, cell_sizes_m: tuple[float, ...]) -> np.ndarray:
    """Sum of value-noise octaves (cell sizes in metres), mean about 0.5, in [0, 1)."""
    total = np.zeros(p.shape[0], dtype=np.float32)
    weights = 0.0
    for octave, size in enumerate(cell_sizes_m):
        w = 1.0 / (octave + 1)
        total += w * _value_noise(table, p * (1.0 / size), np.asarray(key) + 7919 * octave)
        weights += w
    return total / weights


def ground_albedo(table: np.ndarray, xz: np.ndarray, key: int) -> np.ndarray:
    """(M, 2) ground points (x, z) in rect -> (M, 3) RGB albedo: asphalt with lane markings."""
    tone = fbm(table, xz, key, (0.25, 1.0, 4.0))
    grit = _cell_value(table, np.floor(xz * 10.0).astype(np.int64), key + 17)
    lum = 0.22 + 0.30 * tone + 0.10 * grit
    lane = (np.abs(np.abs(xz[:, 0]) - 1.9) < 0.08) & (np.mod(xz[:, 1], 9.0) < 4.0)
    lum = np.where(lane, 0.85, lum)
    return lum[:, None] * np.array([1.0, 0.97, 0.92], dtype=np.float32)


def wall_albedo(table: np.ndarray, xy: np.ndarray, key: int) -> np.ndarray:
    """(M, 2) wall points (x, y) in rect -> (M, 3) RGB albedo: coloured blocks (buildings) + noise."""
    block = np.floor(xy * np.array([1 / 9.0, 1 / 7.0])).astype(np.int64)
    hue = np.stack([_cell_value(table, block, key + c) for c in range(3)], -1)
    detail = fbm(table, xy, key + 5, (0.6, 1.5, 4.0))
    return np.clip(0.2 + 0.5 * hue * (0.3 + 1.4 * detail[:, None]), 0, 1).astype(np.float32)


def environment_radiance(table: np.ndarray, r: np.ndarray, key: int) -> np.ndarray:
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
