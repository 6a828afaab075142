"""Left pixels at candidate depths, projected into the right image with the full P3 (float32); the
objects' pixels packed for that."""

from __future__ import annotations

import numpy as np

from geometry.calib import RectifiedStereo
from geometry.estimator import camera_offsets


def warp_to_right(uv_px: np.ndarray, dz_m: np.ndarray, mask: np.ndarray, z_candidates_m: np.ndarray,
                  stereo: RectifiedStereo) -> tuple[np.ndarray, np.ndarray]:
    """Right-image positions of N x P left pixels put at K candidate object depths.

    uv_px: (N, P, 2) left pixels; dz_m: (N, P) each pixel's depth relative to its object (ignored
    where ``mask`` (N, P) is False); z_candidates_m: (N, K). Pixel i of object n at candidate k
    lies at rect depth ``z[n, k] + dz[n, i]`` on its own left ray. Returns u_r, v_r (N, K, P)
    float32 (1e-4 px is ample for the warp, and the (N, K, P) arrays dominate).
    """
    left, right = camera_offsets(stereo)
    f32 = np.float32
    dz = np.where(mask, dz_m, 0.0).astype(f32)
    z_pix = np.asarray(z_candidates_m).astype(f32)[:, :, None] + dz[:, None, :]
    un = ((uv_px[..., 0] - left.cx) / left.fx).astype(f32)[:, None, :]
    vn = ((uv_px[..., 1] - left.cy) / left.fy).astype(f32)[:, None, :]
    zl = z_pix + f32(left.offset[2])
    inv_zr = f32(1.0) / (z_pix + f32(right.offset[2]))
    u_r = (un * zl + f32(right.offset[0] - left.offset[0])) * (inv_zr * f32(right.fx)) + f32(right.cx)
    v_r = (vn * zl + f32(right.offset[1] - left.offset[1])) * (inv_zr * f32(right.fy)) + f32(right.cy)
    return u_r, v_r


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
