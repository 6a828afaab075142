"""Left pixels at candidate depths, projected into the right image with the full P3 (float32): the
warp's per-pixel terms, which the alignment's kernels (:mod:`geometry.pipeline.match_kernels`)
evaluate per candidate; the objects' pixels packed for that."""

from __future__ import annotations

import numpy as np

from geometry.calib import RectifiedStereo
from geometry.pipeline.cameras import camera_offsets


def warp_coefficients(uv_px: np.ndarray, dz_m: np.ndarray, mask: np.ndarray, stereo: RectifiedStereo
                      ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The per-pixel terms of the warp: (N, P) float32 ``a_u, b_u, a_v, b_v, dz`` such that pixel i
    of object n put at object depth z (rect depth ``z + dz_m[n, i]`` on its own left ray) lands in the
    right image at ``u_r = a_u + b_u / (z + dz)``, ``v_r = a_v + b_v / (z + dz)``, evaluated in float32
    (1e-4 px is ample). uv_px: (N, P, 2) left pixels; dz_m: (N, P) depths relative to the object
    (ignored where ``mask`` (N, P) is False)."""
    left, right = camera_offsets(stereo)
    f32 = np.float32
    # With zl = z + ol_z, zr = z + or_z: u_r = fx_r (un zl + dx) / zr + cx_r
    #   = (fx_r un + cx_r) + fx_r (un (ol_z - or_z) + dx) / zr, so per candidate only 1 / zr and one
    # multiply-add per coordinate are (N, K, P) work; the per-pixel terms are formed once in float64.
    un = (uv_px[..., 0] - left.cx) / left.fx
    vn = (uv_px[..., 1] - left.cy) / left.fy
    dzo = left.offset[2] - right.offset[2]
    a_u = (right.fx * un + right.cx).astype(f32, order="C")
    b_u = (right.fx * (un * dzo + right.offset[0] - left.offset[0])).astype(f32, order="C")
    a_v = (right.fy * vn + right.cy).astype(f32, order="C")
    b_v = (right.fy * (vn * dzo + right.offset[1] - left.offset[1])).astype(f32, order="C")
    dz = (np.where(mask, dz_m, 0.0) + right.offset[2]).astype(f32, order="C")
    return a_u, b_u, a_v, b_v, dz


def compact_pixels(mask: np.ndarray, *arrays: np.ndarray) -> tuple[np.ndarray, ...]:
    """Each object's masked-in pixels moved to the front of its row, in their order, and the pixel
    axis cut to the largest count: (N, P) mask and (N, P, ...) arrays -> (N, P') mask and arrays.

    Every per-pixel value is unchanged; the padded grid (about 40 % of it unused on cars) no longer
    costs warps and samples."""
    n = mask.shape[0]
    width = int(mask.sum(axis=1).max()) if n and mask.size else 0
    order = np.argsort(~mask, axis=1, kind="stable")[:, :width]
    rows = np.arange(n)[:, None]
    return (mask[rows, order], *(a[rows, order] for a in arrays))
