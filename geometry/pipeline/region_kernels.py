"""The valid region's per-pixel loops, compiled with numba: where each pixel's left ray enters its
coarse 3D box (:func:`geometry.pipeline.alignment.ray_box_depth`) and the grey patches of the
left image around the region's pixels (:mod:`geometry.pipeline.surface_alignment`).

In numpy each was a dozen (N, P) or (N, P, 25) temporaries; here one pass per pixel. The
arithmetic is the numpy formulation's (float64 slab test, float32 patches); tests compare them
(tests/geometry/pipeline/test_fast_paths.py).

Arrays: N objects, P pixels, S = (2r+1)^2 patch pixels.
"""

from __future__ import annotations

import math

import numpy as np

from geometry.pipeline.compiled import njit

_F32 = np.float32
_RAY = ("Tuple((float64[:, ::1], boolean[:, ::1]))(float64[:, :, ::1], boolean[:, ::1], float64[::1], "
        "float64[::1], float64[:, ::1], float64[:, ::1], float64[::1], float64, float64)")
_PATCH = ("Tuple((float32[:, :, ::1], float32[:, ::1]))(uint8[:, :, ::1], float64[:, :, ::1], boolean[:, ::1], "
          "int64, int64, int64)")


@njit(inline="always")
def _fmin(a, b):
    """``np.fmin``: the smaller, NaN only where both are."""
    if a != a:
        return b
    return a if (b != b or a <= b) else b


@njit(inline="always")
def _fmax(a, b):
    if a != a:
        return b
    return a if (b != b or a >= b) else b


@njit(_RAY, error_model="numpy")
def ray_box_entry(uv, mask, camera, origin, location, hwl, ry, edge_margin_px, min_incidence_cos):
    """Depth at which each pixel's left ray enters its object's box, and whether that entry counts.

    uv: (N, P, 2) pixels; mask: (N, P); camera: fx, fy, cx, cy of the left camera; origin: (3,) the
    left camera's centre in ``rect``; location (N, 3) bottom centres, hwl (N, 3), ry (N,). A hit is
    masked in, enters in front of the camera, in the box's bottom half, at least ``edge_margin_px``
    from its face's border, on a face whose normal makes a cosine of at least ``min_incidence_cos``
    with the ray (both tests off at 0). Returns depth (N, P) (NaN where no hit) and hit (N, P)."""
    n, p = mask.shape
    fx, fy, cx, cy = camera[0], camera[1], camera[2], camera[3]
    depth = np.full((n, p), np.nan)
    hit = np.zeros((n, p), np.bool_)
    checks = edge_margin_px > 0 or min_incidence_cos > 0
    lo = np.empty(3)
    hi = np.empty(3)
    o = np.empty(3)
    d = np.empty(3)
    entry = np.empty(3)
    point = np.empty(3)
    for i in range(n):
        c, s = math.cos(ry[i]), math.sin(ry[i])
        # object frame: x along the heading, y down (0 at the bottom, -h at the top), z lateral;
        # the rotation's transpose takes rect to it
        rx, rz = origin[0] - location[i, 0], origin[2] - location[i, 2]
        o[0], o[1], o[2] = c * rx - s * rz, origin[1] - location[i, 1], s * rx + c * rz
        h, w, length = hwl[i, 0], hwl[i, 1], hwl[i, 2]
        lo[0], lo[1], lo[2] = -length / 2, -h, -w / 2
        hi[0], hi[1], hi[2] = length / 2, 0.0, w / 2
        for q in range(p):
            if not mask[i, q]:
                continue
            un = (uv[i, q, 0] - cx) / fx
            vn = (uv[i, q, 1] - cy) / fy
            d[0], d[1], d[2] = c * un - s, vn, s * un + c
            t_near, t_far = -np.inf, np.inf
            for k in range(3):
                inv = 1.0 / d[k]
                t1 = (lo[k] - o[k]) * inv
                t2 = (hi[k] - o[k]) * inv
                entry[k] = _fmin(t1, t2)
                t_near = _fmax(t_near, entry[k])
                t_far = _fmin(t_far, _fmax(t1, t2))
            if not (t_near <= t_far and t_near > 0):
                continue
            for k in range(3):
                point[k] = o[k] + t_near * d[k]
            if not point[1] >= -h / 2:
                continue
            z = origin[2] + t_near  # the direction has z = 1 in rect
            if checks:
                face = 0 if entry[0] == t_near else (1 if entry[1] == t_near else 2)
                border = np.inf
                for k in range(3):
                    if k != face:
                        border = min(border, min(point[k] - lo[k], hi[k] - point[k]))
                border_px = border * fx / max(z - origin[2], 1e-6)
                incidence = abs(d[face]) / math.sqrt(d[0] * d[0] + d[1] * d[1] + d[2] * d[2])
                if not (border_px >= edge_margin_px and incidence >= min_incidence_cos):
                    continue
            depth[i, q] = z
            hit[i, q] = True
    return depth, hit


@njit(_PATCH)
def left_patches(rgb, uv, mask, radius, row_lo, row_hi):
    """Zero-mean grey patches of the left image around integer pixels, and their norms.

    rgb: (H, W, 3) uint8; uv: (N, P, 2) integer pixel positions; mask: (N, P); patches are
    (2 radius + 1)^2, row-major; their rows are clipped to ``row_lo .. row_hi - 1`` and their
    columns to the image (the grey is the channels' mean). Returns lz (N, P, S) float32, zero
    where masked out, and lnorm (N, P) float32."""
    n, p = mask.shape
    w = rgb.shape[1]
    side = 2 * radius + 1
    size = side * side
    lz = np.zeros((n, p, size), np.float32)
    lnorm = np.zeros((n, p), np.float32)
    third = _F32(1.0 / 3.0)
    for i in range(n):
        for q in range(p):
            if not mask[i, q]:
                continue
            u, v = np.int64(uv[i, q, 0]), np.int64(uv[i, q, 1])
            total = _F32(0.0)
            for a in range(side):
                y = min(max(v + a - radius, row_lo), row_hi - 1)
                for b in range(side):
                    x = min(max(u + b - radius, 0), w - 1)
                    g = (_F32(rgb[y, x, 0]) + _F32(rgb[y, x, 1]) + _F32(rgb[y, x, 2])) * third
                    lz[i, q, a * side + b] = g
                    total += g
            mean = total / _F32(size)
            square = _F32(0.0)
            for t in range(size):
                centred = lz[i, q, t] - mean
                lz[i, q, t] = centred
                square += centred * centred
            lnorm[i, q] = np.sqrt(square)
    return lz, lnorm
