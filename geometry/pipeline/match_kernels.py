"""The dense alignment's two inner loops, compiled with numba: the SSD cost of the depth search
(:func:`geometry.pipeline.alignment.photometric_cost`) and the cells' NCC curves of the front-surface
refinement (:mod:`geometry.pipeline.surface_alignment`).

Both visit every (object, candidate depth, pixel): warp the pixel into the right image, sample it
bilinearly, compare, accumulate. In numpy each step was an (N, K, P) array (an (N, K, P, 25) one
for the NCC patches) written and read back; here only the sums are stored. The arithmetic is that
of the numpy formulation they replace: the warp of :func:`geometry.pipeline.warp.warp_coefficients`
in float32, OpenCV's bilinear ``remap`` (exact weights with float maps) with its replicated border,
float32 samples; only the order of the sums differs (tests/geometry/pipeline/test_fast_paths.py).

One thread each, compiled at import or loaded from numba's cache
(:mod:`geometry.pipeline.compiled`).

Arrays: N objects, K candidate depths, P pixels, C cells; coefficient arrays (N, P) float32.
"""

from __future__ import annotations

import numpy as np

from geometry.pipeline.compiled import njit

_F32 = np.float32
# reassociation lets the compiler vectorise the sums; NaN and inf keep their IEEE meaning (no
# "nnan"/"ninf"): the kernels test for them
_FAST = {"reassoc", "contract", "arcp", "nsz"}
_COEF = "float32[:, ::1]"
_SSD = (f"Tuple((float64[:, ::1], int64[:, ::1]))(float32[:, :, ::1], int64, {_COEF}, {_COEF}, {_COEF}, {_COEF}, "
        f"{_COEF}, boolean[:, ::1], float32[:, ::1], float32[:, :, ::1])")
_NCC = (f"Tuple((float64[:, :, ::1], int64[:, ::1]))(float32[:, ::1], int64, int64, {_COEF}, {_COEF}, {_COEF}, "
        f"{_COEF}, {_COEF}, boolean[:, ::1], float32[:, ::1], float32[:, :, ::1], float32[:, ::1], int64[:, ::1], "
        "int64)")


@njit(inline="always")
def _split(x):
    """Integer part (int64) and fraction (float32) of a sample position."""
    f = np.floor(x)
    return np.int64(f), x - f


@njit(inline="always")
def _warped(a_u, b_u, a_v, b_v, dz, i, q, z, row0):
    """Position in the right band (rows from ``row0``) of pixel q of object i at object depth z."""
    inv = _F32(1.0) / (z + dz[i, q])
    return a_u[i, q] + b_u[i, q] * inv, a_v[i, q] + b_v[i, q] * inv - _F32(row0)


@njit(_SSD, fastmath=_FAST)
def ssd_sums(right, row0, a_u, b_u, a_v, b_v, dz, mask, z, left):
    """Sum over pixels of the RGB SSD between the left pixel and the right image at its warp, and
    the count of pixels that land inside the right image, per object and candidate.

    right: (rows, W, 3) float32 rows of the right image from ``row0``; a_u .. dz: the warp's
    coefficients (N, P); mask: (N, P) bool; z: (N, K) float32 object depths; left: (N, P, 3)
    float32 left samples. Returns total (N, K) float64 and count (N, K) int64."""
    n, p = a_u.shape
    k = z.shape[1]
    h, w = right.shape[0], right.shape[1]
    total = np.zeros((n, k))
    count = np.zeros((n, k), np.int64)
    u_max, v_max = _F32(w - 1), _F32(h - 1)
    one = _F32(1.0)
    for i in range(n):
        for j in range(k):
            zj = z[i, j]
            acc = 0.0
            c = 0
            for q in range(p):
                if not mask[i, q]:
                    continue
                u, v = _warped(a_u, b_u, a_v, b_v, dz, i, q, zj, row0)
                if not (u >= 0 and u <= u_max and v >= 0 and v <= v_max):
                    continue
                x0, fx = _split(u)
                y0, fy = _split(v)
                x1, y1 = min(x0 + 1, w - 1), min(y0 + 1, h - 1)
                w00, w01 = (one - fy) * (one - fx), (one - fy) * fx
                w10, w11 = fy * (one - fx), fy * fx
                s = _F32(0.0)
                for ch in range(3):
                    val = (right[y0, x0, ch] * w00 + right[y0, x1, ch] * w01
                           + right[y1, x0, ch] * w10 + right[y1, x1, ch] * w11)
                    d = val - left[i, q, ch]
                    s += d * d
                acc += s
                c += 1
            total[i, j] = acc
            count[i, j] = c
    return total, count


@njit(_NCC, fastmath=_FAST)
def ncc_cell_means(grey, row0, radius, a_u, b_u, a_v, b_v, dz, textured, z, lz, lnorm, cell, n_cells):
    """Each cell's mean zero-mean NCC between the left patches and the right image's patches at
    the warp, per object and candidate; a pixel whose right patch leaves the image's columns, or
    whose NCC is undefined, scores -1.

    grey: (rows, W) float32 right grey band from ``row0``; radius: patches are (2r+1)^2; a_u .. dz:
    the warp's coefficients (N, P); textured: (N, P) bool pixels in use; z: (N, K) float32; lz:
    (N, P, S) float32 zero-mean left patches, row-major; lnorm: (N, P) their norms; cell: (N, P)
    int64 cell of each pixel. Returns curve (N, K, C) float64 and count (N, C) int64."""
    n, p = a_u.shape
    k = z.shape[1]
    h, w = grey.shape
    r = radius
    side = 2 * r + 1
    inv_s = _F32(1.0 / (side * side))
    curve = np.zeros((n, k, n_cells))
    count = np.zeros((n, n_cells), np.int64)
    u_min, u_max = _F32(r), _F32(w - 1 - r)
    one = _F32(1.0)
    rows = np.empty((side + 1, side), np.float32)
    for i in range(n):
        for q in range(p):
            if textured[i, q]:
                count[i, cell[i, q]] += 1
        for j in range(k):
            zj = z[i, j]
            for q in range(p):
                if not textured[i, q]:
                    continue
                u, v = _warped(a_u, b_u, a_v, b_v, dz, i, q, zj, row0)
                ncc = -1.0
                if u >= u_min and u <= u_max:
                    x0, fx = _split(u)
                    y0, fy = _split(v)
                    # the patch's (2r+2) x (2r+2) block read once and interpolated along the rows;
                    # rows beyond the band repeat its border
                    for a in range(side + 1):
                        ra = min(max(y0 + a - r, 0), h - 1)
                        for b in range(side):
                            c0 = x0 + b - r
                            rows[a, b] = grey[ra, c0] * (one - fx) + grey[ra, min(c0 + 1, w - 1)] * fx
                    total = _F32(0.0)
                    square = _F32(0.0)
                    dot = _F32(0.0)
                    for a in range(side):
                        for b in range(side):
                            val = rows[a, b] * (one - fy) + rows[a + 1, b] * fy
                            total += val
                            square += val * val
                            dot += val * lz[i, q, a * side + b]
                    var = max(square - total * total * inv_s, _F32(0.0))
                    den = np.sqrt(var) * lnorm[i, q]
                    if den > 0:
                        value = dot / den
                        if np.isfinite(value):
                            ncc = value
                curve[i, j, cell[i, q]] += ncc
            for c in range(n_cells):
                curve[i, j, c] /= max(count[i, c], 1)
    return curve, count
