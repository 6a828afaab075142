"""Front-surface refinement of the dense alignment: real cars are not their boxes.

The paper's alignment puts every pixel of the valid region on the coarse 3D box's surface and
minimises the SSD over the box depth. A real car's visible surface lies behind its tight box
almost everywhere (rounded corners, a receding lower bumper, sloped hood and trunk, wheels set in,
the road under the car): the SSD minimum is where the box face sits at a typical pixel's depth,
i.e. too deep by the median recess. The tight box's faces touch the car's *nearest* points.

So, starting from the SSD depth ``z0``:

1. candidate box depths evenly spaced in disparity within 1 m either side of ``z0``; every pixel
   of the region (every 2nd pixel of the region's grid, at most 3000) scores each by the
   zero-mean NCC of a 5 x 5 grey patch warped like the SSD's pixels (robust to the gain and
   specular differences of the views);
2. the region is cut into 6 x 4 cells; a cell's curve is the mean NCC of its textured pixels (a
   single pixel's match is too noisy at range), and the cell's depth the parabola vertex through
   its best three candidates;
3. a cell counts only with enough textured pixels (20; 5 where fewer than 3 cells have 20), a
   clear peak (NCC >= 0.6) and that peak inside the searched window: cells that disagree with the
   box model by more than the window (an occluder, the background) or match nothing are dropped,
   and so is a cell more than 3 robust
   standard deviations (at least 0.3 m) in front of the cells' median: nothing of a car lies in
   front of its box face, so that is a mismatch, and a low quantile of few cells would follow it;
4. the box depth is a low quantile of the cells' depths: the box face goes to the front part of
   the visible surface instead of its median. Not their minimum: noise spreads the cells both
   ways. How low depends on that noise, which grows with the square of the depth at a fixed
   disparity error: 15 % up to 15 m, rising to 35 % at 30 m and beyond (a lower quantile there
   would follow the noise in front of the car; with the network's boxes, dimensions and yaw the
   cells scatter more than with exact ones, docs/GEOMETRY.md section 2b);
5. optionally (``residual_recess_m``, off by default), a residual recess is taken off near
   cars: the quantile's cell still lies behind the face by the recess of the surface it covers
   (a cell averages its area; a tight face touches only a bumper line), e.g. 4 cm up to 10 m
   fading to none at 20 m on exact synthetic boxes.

Arrays: N objects, P pixels (the valid region's grid), K candidates, S patch pixels, C cells.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from geometry.calib import RectifiedStereo
from geometry.pipeline.compiled import kernel_array
from geometry.pipeline.match_kernels import ncc_cell_means
from geometry.pipeline.region_kernels import left_patches
from geometry.pipeline.warp import compact_pixels, warp_coefficients
from geometry.shapes import check_shape


_CHANNEL_MEAN = np.full((1, 3), 1.0 / 3.0, dtype=np.float32)


@dataclass(frozen=True)
class FrontSurfaceOptions:
    """max_forward_m / max_back_m / candidates: the depths searched around the SSD depth; patch_radius:
    patches are (2r+1)^2 pixels; min_texture: grey standard deviation a left patch needs;
    min_ncc: a cell's peak must correlate at least this well; quantile_near / quantile_far: of the
    kept cells' depths, at SSD depths up to ``quantile_ramp_m[0]`` / from ``quantile_ramp_m[1]``
    (linear between); cells: (columns, rows) of the region's grid; min_pixels: textured pixels a
    cell needs, ``fallback_min_pixels`` for an object where fewer than ``min_cells`` cells have
    ``min_pixels`` (smooth paint); min_cells: fewer kept cells and the SSD depth stays;
    max_pixels: pixels scored per object; residual_recess_m: taken off the refined depth at SSD
    depths up to ``residual_recess_ramp_m[0]``, fading linearly to zero at
    ``residual_recess_ramp_m[1]`` (0, the default, disables it; docs/GEOMETRY.md sections 2a, 2b)."""

    max_forward_m: float = 1.0
    max_back_m: float = 1.0
    candidates: int = 13
    patch_radius: int = 2
    min_texture: float = 3.0
    min_ncc: float = 0.6
    quantile_near: float = 0.15
    quantile_far: float = 0.35
    quantile_ramp_m: tuple[float, float] = (15.0, 30.0)
    outlier_sigmas: float = 3.0
    outlier_floor_m: float = 0.3
    cells: tuple[int, int] = (6, 4)
    min_pixels: int = 20
    fallback_min_pixels: int = 5
    min_cells: int = 3
    max_pixels: int = 3000
    residual_recess_m: float = 0.0
    residual_recess_ramp_m: tuple[float, float] = (10.0, 20.0)


@dataclass(frozen=True)
class FrontSurfaceResult:
    """depth_m: (N,) refined box depth (``z0`` where not refined); refined: (N,) bool;
    n_cells: (N,) cells kept; cell_depth_m: (N, C) each cell's box depth (NaN where not kept;
    cells row-major, ``cells[0]`` per row)."""

    depth_m: np.ndarray
    refined: np.ndarray
    n_cells: np.ndarray
    cell_depth_m: np.ndarray


def grey_rows(rgb: np.ndarray, rows: tuple[int, int]) -> tuple[np.ndarray, int]:
    """Rows ``rows[0] .. rows[1] - 1`` (clipped) of an RGB image as float32 grey (the channels' mean),
    and the first row."""
    h = rgb.shape[0]
    r0, r1 = max(int(rows[0]), 0), min(int(rows[1]), h)
    r1 = max(r1, min(r0 + 2, h))
    return grey_of(np.ascontiguousarray(rgb[r0:r1], dtype=np.float32)), r0


def grey_of(band: np.ndarray) -> np.ndarray:
    """(rows, W, 3) float32 RGB -> (rows, W) float32 grey, the channels' mean."""
    # OpenCV's per-pixel 1 x 3 transform: the same mean as numpy's (to 2e-5), 15x faster than a
    # reduction over a trailing axis of 3, which was a third of the refinement's cost
    return cv2.transform(band, _CHANNEL_MEAN)


def grey_margin(options: FrontSurfaceOptions) -> int:
    """Rows of grey band needed above and below the region's rows: the patch radius, and the right
    view's row offset (a fraction of a pixel in KITTI) with room to spare."""
    return int(options.patch_radius) + 8


def low_quantile(values: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Per-row linear-interpolation quantile ``q`` (N,) of (N, C) values ignoring NaN (NaN where a row
    has none); ``np.nanquantile`` with one level per row, without its per-row Python loop."""
    srt = np.sort(np.where(np.isnan(values), np.inf, values), axis=1)
    m = np.isfinite(srt).sum(axis=1)
    pos = np.clip(q, 0.0, 1.0) * np.maximum(m - 1, 0)
    lo = np.floor(pos).astype(np.int64)
    hi = np.minimum(lo + 1, np.maximum(m - 1, 0))
    rows = np.arange(values.shape[0])
    frac = pos - lo
    a, b = srt[rows, lo], srt[rows, hi]
    with np.errstate(invalid="ignore"):  # rows without values: inf - inf, replaced below
        out = a + np.where(frac > 0, (b - a) * frac, 0.0)
    return np.where(m > 0, out, np.nan)


def _sample(grey: np.ndarray, row0: int, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Bilinear samples of a grey row image at full-image positions (u, v of equal shapes; remap maps
    are 2D with sides < 32767, so the samples go in rows of as many trailing axes as fit)."""
    shape = u.shape
    cols = 1
    for size in shape[::-1]:
        if cols * size >= 32767:
            break
        cols *= size
    map_u = np.asarray(u, dtype=np.float32).reshape(-1, cols)
    map_v = np.asarray(v, dtype=np.float32)
    map_v = (map_v if row0 == 0 else map_v - np.float32(row0)).reshape(-1, cols)
    out = np.empty(map_u.shape, dtype=np.float32)
    for r0 in range(0, map_u.shape[0], 32000):  # a few calls at most
        out[r0:r0 + 32000] = cv2.remap(grey, map_u[r0:r0 + 32000], map_v[r0:r0 + 32000],
                                       interpolation=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    return out.reshape(shape)


def _zero_mean(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    x = x - x.mean(axis=-1, keepdims=True)
    return x, np.sqrt(np.einsum("...s,...s->...", x, x))


def front_surface_depth(left_rgb: np.ndarray, right_rgb: np.ndarray, uv_px: np.ndarray, dz_m: np.ndarray,
                        mask: np.ndarray, z0_m: np.ndarray, stereo: RectifiedStereo,
                        options: FrontSurfaceOptions = FrontSurfaceOptions(),
                        grey: tuple[np.ndarray, np.ndarray, int] | None = None) -> FrontSurfaceResult:
    """Refine N box depths ``z0_m`` (N,) to the front of the visible surface.

    uv_px: (N, P, 2) left pixels of the valid region; dz_m: (N, P) their depth offsets from the
    box (the box's own shape); mask: (N, P) bool, pixels in use. grey: optional (left, right, row0)
    grey bands (:func:`grey_rows` of both images, the same rows, covering the region's rows with
    ``grey_margin(options)`` above and below): the caller's, instead of converting the images again;
    left may be None: then the left patches come straight from ``left_rgb`` where the pixels are
    integer (the valid region's grid), with no band converted.
    """
    # every stride-th pixel of the region's grid: the cells average their pixels' NCC curves, so
    # half of the grid gives nearly the same depths at about half the cost (a 600-pixel grid,
    # synthetic 0-20 m: 0.059 against 0.054 m)
    stride = max(1, -(-mask.shape[1] // max(int(options.max_pixels), 1)))
    mask, uv_px, dz_m = compact_pixels(mask[:, ::stride], uv_px[:, ::stride], dz_m[:, ::stride])
    n = mask.shape[0]
    z0 = np.asarray(z0_m, dtype=np.float64)
    ncols, nrows = options.cells
    if n == 0 or not mask.any():
        return _unrefined(z0, n, ncols * nrows)
    fb = stereo.fx * stereo.baseline_m
    r = int(options.patch_radius)
    if grey is None:
        v_used = uv_px[..., 1][mask]
        m = grey_margin(options)
        rows = (int(v_used.min()) - m, int(v_used.max()) + m + 1)
        grey_l, row0 = grey_rows(left_rgb, rows)
        grey_r, _ = grey_rows(right_rgb, rows)
    else:
        grey_l, grey_r, row0 = grey
    disp = _candidate_disparities(z0, fb, options)                          # (N, K)

    u = uv_px[..., 0].astype(np.float32)
    v = uv_px[..., 1].astype(np.float32)
    lz, lnorm = _left_patches(left_rgb, grey_l, grey_r.shape[0], row0, uv_px, mask, r)
    texture = lnorm / np.sqrt(np.float32(lz.shape[-1]))
    textured = mask & (texture >= options.min_texture)
    cell = _cell_of_pixels(u, v, mask, ncols, nrows)
    if not textured.any():
        return _unrefined(z0, n, ncols * nrows)
    # only the textured pixels enter a curve: the right image is matched for them alone
    textured, uv_px, dz_m, lz, lnorm, cell = compact_pixels(textured, uv_px, dz_m, lz, lnorm, cell)
    curve, count = _cell_curves(grey_r, row0, r, uv_px, dz_m, textured, fb / disp, stereo, lz, lnorm, cell,
                                ncols * nrows)
    cell_depth, keep = _cell_depths(curve, count, disp, fb, options)
    n_kept = keep.sum(axis=1)
    refined = n_kept >= options.min_cells
    z_a, z_b = options.quantile_ramp_m
    level = options.quantile_near + (options.quantile_far - options.quantile_near) * np.clip(
        (z0 - z_a) / max(z_b - z_a, 1e-9), 0.0, 1.0)
    r_a, r_b = options.residual_recess_ramp_m
    recess = options.residual_recess_m * np.clip((r_b - z0) / max(r_b - r_a, 1e-9), 0.0, 1.0)
    q = low_quantile(cell_depth, level) - recess
    return FrontSurfaceResult(np.where(refined, q, z0), refined, n_kept, cell_depth)


def _unrefined(z0: np.ndarray, n: int, n_cells: int) -> FrontSurfaceResult:
    """All N depths left at the SSD depth: no pixel, or no textured pixel, to refine them with."""
    return FrontSurfaceResult(z0.copy(), np.zeros(n, bool), np.zeros(n, np.int64), np.full((n, n_cells), np.nan))


def _candidate_disparities(z0: np.ndarray, fb: float, options: FrontSurfaceOptions) -> np.ndarray:
    """(N, K) candidate disparities (of the box centre), evenly spaced from ``max_back_m`` behind the
    SSD depth to ``max_forward_m`` in front of it.

    The SSD depth is too deep by about the median recess, never by metres, so a match further away
    is another surface (an occluder, the background).
    """
    z_far = z0 + options.max_back_m
    z_near = np.maximum(z0 - options.max_forward_m, 0.5 * z0)
    steps = np.linspace(0.0, 1.0, options.candidates)[None, :]
    return fb / z_far[:, None] + (fb / z_near - fb / z_far)[:, None] * steps


def _left_patches(left_rgb: np.ndarray, grey_l: np.ndarray | None, band_rows: int, row0: int, uv_px: np.ndarray,
                  mask: np.ndarray, radius: int) -> tuple[np.ndarray, np.ndarray]:
    """(N, P, S) float32 zero-mean grey patches of the left image around the pixels, and (N, P)
    their norms; the patches' rows are those of the band from ``row0`` (``band_rows`` rows, the
    right band's).

    The valid region's grid is integer pixels: their patches are read straight from ``left_rgb``.
    Other positions are sampled bilinearly from ``grey_l``, the left grey band (converted here when
    None).
    """
    h = left_rgb.shape[0]
    check_shape(uv_px, (*np.shape(mask), 2), "uv_px")  # the kernel indexes without bounds checks
    if np.array_equal(uv_px, np.rint(uv_px)):
        return left_patches(kernel_array(left_rgb, np.uint8), kernel_array(uv_px, np.float64),
                            kernel_array(mask, np.bool_), int(radius), max(row0, 0), min(row0 + band_rows, h))
    if grey_l is None:
        grey_l, _ = grey_rows(left_rgb, (row0, row0 + band_rows))
    du, dv = (g.ravel().astype(np.float32) for g in np.meshgrid(np.arange(-radius, radius + 1),
                                                                 np.arange(-radius, radius + 1)))
    u = uv_px[..., 0].astype(np.float32)[..., None]
    v = uv_px[..., 1].astype(np.float32)[..., None]
    return _zero_mean(_sample(grey_l, row0, u + du, v + dv))


def _cell_of_pixels(u: np.ndarray, v: np.ndarray, mask: np.ndarray, ncols: int, nrows: int) -> np.ndarray:
    """(N, P) int64 cell (row-major) of each pixel in its region's ``ncols`` x ``nrows`` grid.

    Each cell's NCC curve is the mean of its textured pixels' (a per-pixel match is too noisy at
    20 m and beyond: 0.3 px is 0.7 m at 30 m).
    """
    big = 1e9
    u_lo = np.min(np.where(mask, u, big), axis=1, keepdims=True)
    u_hi = np.max(np.where(mask, u, -big), axis=1, keepdims=True)
    v_lo = np.min(np.where(mask, v, big), axis=1, keepdims=True)
    v_hi = np.max(np.where(mask, v, -big), axis=1, keepdims=True)
    cu = np.clip(((u - u_lo) / np.maximum(u_hi - u_lo + 1, 1) * ncols).astype(np.int64), 0, ncols - 1)
    cv = np.clip(((v - v_lo) / np.maximum(v_hi - v_lo + 1, 1) * nrows).astype(np.int64), 0, nrows - 1)
    return cv * ncols + cu


def _cell_curves(grey_r: np.ndarray, row0: int, r: int, uv_px: np.ndarray, dz_m: np.ndarray, textured: np.ndarray,
                 z_cand: np.ndarray, stereo: RectifiedStereo, lz: np.ndarray, lnorm: np.ndarray, cell: np.ndarray,
                 n_cells: int) -> tuple[np.ndarray, np.ndarray]:
    """(N, K, C) each cell's mean NCC at the (N, K) candidate depths ``z_cand``, and (N, C) its
    textured pixels; ``lz``, ``lnorm``: the zero-mean left patches (N, P, S) and their norms."""
    return ncc_cell_means(kernel_array(grey_r, np.float32), row0, r, *warp_coefficients(uv_px, dz_m, textured, stereo),
                          kernel_array(textured, np.bool_), kernel_array(z_cand, np.float32),
                          kernel_array(lz, np.float32), kernel_array(lnorm, np.float32), kernel_array(cell, np.int64),
                          n_cells)


def _cell_depths(curve: np.ndarray, count: np.ndarray, disp: np.ndarray, fb: float, options: FrontSurfaceOptions
                 ) -> tuple[np.ndarray, np.ndarray]:
    """(N, C) each cell's box depth at the parabola vertex of its best three candidates (NaN where
    the cell is not kept), and (N, C) bool the kept cells: a clear peak inside the searched window,
    enough textured pixels, and not far in front of the other cells."""
    k = disp.shape[1]
    best = curve.argmax(axis=1)                                                      # (N, C)
    take = lambda a, j: np.take_along_axis(a, j[:, None, :], axis=1)[:, 0, :]  # noqa: E731
    c0 = take(curve, best)
    interior = (best > 0) & (best < k - 1)
    cm = take(curve, np.clip(best - 1, 0, k - 1))
    cp = take(curve, np.clip(best + 1, 0, k - 1))
    denom = cm - 2.0 * c0 + cp
    with np.errstate(divide="ignore", invalid="ignore"):
        off = np.where(denom < 0, 0.5 * (cm - cp) / denom, 0.0)
    off = np.clip(np.where(np.isfinite(off), off, 0.0), -0.5, 0.5)
    step = disp[:, 1:2] - disp[:, 0:1]
    disp_px = np.take_along_axis(disp, best, axis=1) + off * step
    peaked = interior & (c0 >= options.min_ncc)
    keep = peaked & (count >= options.min_pixels)
    few = keep.sum(axis=1) < options.min_cells
    keep[few] = peaked[few] & (count[few] >= options.fallback_min_pixels)
    cell_depth = np.where(keep, fb / np.maximum(disp_px, 1e-6), np.nan)
    # nothing of a car lies in front of its box face: a cell far in front of the others is a
    # mismatch (or an occluder), and a low quantile of few cells would follow it
    some = keep.any(axis=1, keepdims=True)  # rows without cells: zeros, not an all-NaN median
    half = np.full(curve.shape[0], 0.5)  # the median, as the sort-based quantile (np.nanmedian loops over rows)
    centre = low_quantile(np.where(some, cell_depth, 0.0), half)[:, None]
    spread = 1.4826 * low_quantile(np.where(some, np.abs(cell_depth - centre), 0.0), half)[:, None]
    front_limit = centre - np.maximum(options.outlier_sigmas * spread, options.outlier_floor_m)
    keep &= ~(cell_depth < front_limit)
    return np.where(keep, cell_depth, np.nan), keep
