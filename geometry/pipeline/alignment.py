"""Dense 3D box alignment (paper section 5; docs/GEOMETRY.md section 2), batched as (N, K, P) arrays.

Only the box's depth ``z`` is searched. For the pixels of the valid region (between the boundary
keypoints, in the bottom half of the coarse 3D box) the depth of each pixel relative to the box
centre, ``dz_i``, is read off the coarse box by intersecting the pixel's ray with it. A candidate
depth ``z_k`` puts pixel i at depth ``z_k + dz_i`` on its own left ray; that point is projected into
the right image with the full P3, the right image is sampled there bilinearly, and the cost is the
SSD over RGB against the left pixel, averaged over the pixels that land inside the right image.

Search: ``coarse_count`` depths ``coarse_step_m`` apart centred on the start, then ``fine_count``
depths ``fine_step_m`` apart centred on the coarse best, then a parabola through the fine best and
its two neighbours, so that the result is not quantised to the fine step.

Arrays: N objects, K depth candidates, P pixels per object (padded; ``mask`` says which are real).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from geometry.calib import RectifiedStereo
from geometry.pipeline.cameras import camera_offsets
from geometry.errors import ShapeError
from geometry.shapes import check_shape
from geometry.pipeline.surface_alignment import FrontSurfaceOptions, front_surface_depth, grey_margin, grey_of
from geometry.pipeline.compiled import kernel_array
from geometry.pipeline.match_kernels import ssd_sums
from geometry.pipeline.region_kernels import ray_box_entry
from geometry.pipeline.warp import compact_pixels, warp_coefficients

# Rows converted above and below the left pixels used: covers the right view's row offset.
_ROW_MARGIN = 6

# at most this many objects share one batch of cost arrays: their size grows with the objects times
# the pixel grid (60 copies of a validation frame's largest boxes: 74 MiB peak in groups of 8, 107 in one)
_OBJECTS_PER_BATCH = 8

ALIGN_OK = "aligned"
ALIGN_TOO_FEW_PIXELS = "too_few_pixels"


@dataclass(frozen=True)
class AlignmentOptions:
    """coarse/fine: the enumerated depths (count, spacing in metres); max_pixels: at most this many
    pixels per object (a regular grid with a per-object stride covers the whole valid region);
    min_pixels: fewer valid pixels than this and the object keeps its coarse depth;
    min_depth_m: candidates that would put any pixel nearer than this are skipped;
    subpixel: "parabola" (refine between fine steps) or "none";
    surface: "box" (the paper: the SSD depth, every pixel on the box) or "front" (then the
    front-surface refinement of :mod:`geometry.pipeline.surface_alignment`, with ``front``)."""

    coarse_count: int = 50
    coarse_step_m: float = 0.5
    fine_count: int = 20
    fine_step_m: float = 0.05
    max_pixels: int = 5000
    min_pixels: int = 30
    min_depth_m: float = 0.5
    subpixel: str = "parabola"
    edge_margin_px: float = 1.5
    min_incidence_cos: float = 0.2
    coarse_pixel_stride: int = 3
    surface: str = "front"
    front: FrontSurfaceOptions = FrontSurfaceOptions()


@dataclass(frozen=True)
class AlignmentResult:
    """depth_m: (N,) aligned depth of the box centre (the start depth where not aligned).
    aligned: (N,) bool. status: (N,) str, "aligned" or "too_few_pixels".
    n_pixels: (N,) int valid pixels used. cost: (N,) mean SSD per pixel at the best fine candidate."""

    depth_m: np.ndarray
    aligned: np.ndarray
    status: np.ndarray
    n_pixels: np.ndarray
    cost: np.ndarray


@dataclass(frozen=True)
class RowImage:
    """Rows ``row0 .. row0 + height - 1`` of an RGB image as (rows, W, 3) float32, for sampling."""

    pixels: np.ndarray
    row0: int = 0

    @property
    def width(self) -> int:
        return int(self.pixels.shape[1])

    @property
    def height(self) -> int:
        return int(self.pixels.shape[0])


def row_image(rgb: np.ndarray, rows: tuple[int, int] | None = None) -> RowImage:
    """(H, W, 3) uint8 (or float) RGB -> :class:`RowImage` of rows ``rows[0] .. rows[1] - 1``
    (default all; clipped to the image, at least two rows)."""
    img = np.asarray(rgb)
    check_shape(img, ("H", "W", 3), "image")
    h, w = img.shape[:2]
    if h < 2 or w < 2:
        raise ShapeError(f"image: expected at least 2x2 pixels, got {w}x{h}")
    r0, r1 = (0, h) if rows is None else (max(int(rows[0]), 0), min(int(rows[1]), h))
    if r1 - r0 < 2:
        r0 = max(min(r0, h - 2), 0)
        r1 = r0 + 2
    return RowImage(pixels=np.ascontiguousarray(img[r0:r1], dtype=np.float32), row0=r0)


_MAP_COLS = 1024  # cv2.remap maps are 2D with sides < 32767: samples go in rows of this length


def bilinear_sample(image: RowImage, u_px: np.ndarray, v_px: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Sample an image bilinearly at real pixel positions (pixel centres at integer coordinates).

    u_px, v_px: any equal shapes S, full-image pixels. Returns values S + (3,) float32 RGB and
    inside S bool (positions outside the image's rows or [0, W-1] are clamped to the border and
    reported as not inside). The interpolation is OpenCV's ``remap`` (INTER_LINEAR) with float
    maps on a float image: exact bilinear weights, to float32 rounding.
    """
    shape = np.shape(u_px)
    w, h = image.width, image.height
    v_local = np.asarray(v_px) - image.row0
    inside = (u_px >= 0) & (u_px <= w - 1) & (v_local >= 0) & (v_local <= h - 1)
    m = math.prod(shape)
    if len(shape) >= 2 and 0 < shape[-1] < 32767 and m // shape[-1] < 32767:
        # the sample array itself is the 2D map (no copy when it is already float32)
        map_u = np.asarray(u_px, dtype=np.float32).reshape(-1, shape[-1])
        map_v = np.asarray(v_local, dtype=np.float32).reshape(-1, shape[-1])
        out = cv2.remap(image.pixels, map_u, map_v, interpolation=cv2.INTER_LINEAR,
                        borderMode=cv2.BORDER_REPLICATE)
        return out.reshape(*shape, 3), inside
    rows = max(-(-m // _MAP_COLS), 1)
    if rows >= 32767:
        raise ShapeError(f"bilinear_sample: {m} samples exceed one remap call")
    map_u = np.zeros(rows * _MAP_COLS, dtype=np.float32)
    map_v = np.zeros(rows * _MAP_COLS, dtype=np.float32)
    map_u[:m] = np.ravel(u_px)
    map_v[:m] = np.ravel(v_local)
    out = cv2.remap(image.pixels, map_u.reshape(rows, _MAP_COLS), map_v.reshape(rows, _MAP_COLS),
                    interpolation=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    return out.reshape(-1, 3)[:m].reshape(*shape, 3), inside


def valid_region_pixels(boxes_left: np.ndarray, boundary_u: np.ndarray, image_size: tuple[int, int],
                        max_pixels: int) -> tuple[np.ndarray, np.ndarray]:
    """The candidate pixels of each object: integer pixels of the left box between the boundary
    keypoints and below the box's middle row, on a grid whose stride keeps at most ``max_pixels``.

    boxes_left: (N, 4) x1 y1 x2 y2 pixels; boundary_u: (N, 2) pixels (NaN = the box edges).
    Returns uv (N, P, 2) float64 pixel coordinates and mask (N, P) bool, P = max_pixels.
    (The 3D bottom-half test comes later, in :func:`ray_box_depth`.)
    """
    boxes = np.asarray(boxes_left, dtype=np.float64)
    check_shape(boxes, ("N", 4), "boxes_left")
    bnd = np.asarray(boundary_u, dtype=np.float64)
    check_shape(bnd, (boxes.shape[0], 2), "boundary_u")
    width, height = image_size
    lo_u = np.fmax(boxes[:, 0], np.where(np.isfinite(bnd[:, 0]), bnd[:, 0], -np.inf))
    hi_u = np.fmin(boxes[:, 2], np.where(np.isfinite(bnd[:, 1]), bnd[:, 1], np.inf))
    u0 = np.ceil(np.clip(lo_u, 0, width - 1))
    u1 = np.floor(np.clip(hi_u, 0, width - 1))
    v0 = np.ceil(np.clip(0.5 * (boxes[:, 1] + boxes[:, 3]), 0, height - 1))
    v1 = np.floor(np.clip(boxes[:, 3], 0, height - 1))
    span_u = np.maximum(u1 - u0 + 1, 0)
    span_v = np.maximum(v1 - v0 + 1, 0)
    stride = np.maximum(1.0, np.ceil(np.sqrt(span_u * span_v / max_pixels)))
    nu = np.ceil(span_u / stride)
    nv = np.ceil(span_v / stride)
    # Enlarge the stride until the grid fits (the ceil above can overshoot by a row or column).
    over = nu * nv > max_pixels
    while np.any(over):
        stride = np.where(over, stride + 1, stride)
        nu, nv = np.ceil(span_u / stride), np.ceil(span_v / stride)
        over = nu * nv > max_pixels
    p = np.arange(max_pixels)
    nu_safe = np.maximum(nu, 1)[:, None]
    col = p[None, :] % nu_safe
    row = p[None, :] // nu_safe
    mask = (row < nv[:, None]) & (nu[:, None] > 0)
    # Centre the grid in the region so the leftover margin is shared by both sides.
    off_u = 0.5 * (span_u - ((nu - 1) * stride + 1))
    off_v = 0.5 * (span_v - ((nv - 1) * stride + 1))
    u = u0[:, None] + np.floor(off_u)[:, None] + col * stride[:, None]
    v = v0[:, None] + np.floor(off_v)[:, None] + row * stride[:, None]
    uv = np.stack([np.where(mask, u, 0.0), np.where(mask, v, 0.0)], axis=-1)
    return uv, mask


def ray_box_depth(uv_px: np.ndarray, mask: np.ndarray, stereo: RectifiedStereo, location: np.ndarray,
                  dimensions_hwl: np.ndarray, rotation_y: np.ndarray, edge_margin_px: float = 0.0,
                  min_incidence_cos: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Depth at which each pixel's left ray enters the object's 3D box (slab test, object frame).

    uv_px: (N, P, 2); mask: (N, P); location: (N, 3) bottom centre; dimensions_hwl: (N, 3);
    rotation_y: (N,). Returns depth_m (N, P) ``rect`` z of the entry point, and hit (N, P) bool:
    masked in, the ray hits the box, the entry point lies in the box's bottom half, at least
    ``edge_margin_px`` (image pixels) from the edges of its face, on a face whose normal makes a
    cosine of at least ``min_incidence_cos`` with the ray.
    """
    left, _ = camera_offsets(stereo)
    n, p = np.shape(mask)
    # the kernel indexes without bounds checks: the shapes are checked here
    for name, values, shape in (("uv_px", uv_px, (n, p, 2)), ("location", location, (n, 3)),
                                ("dimensions_hwl", dimensions_hwl, (n, 3)), ("rotation_y", rotation_y, (n,))):
        check_shape(np.asarray(values), shape, name)
    return ray_box_entry(kernel_array(uv_px, np.float64), kernel_array(mask, np.bool_),
                         np.array([left.fx, left.fy, left.cx, left.cy]), kernel_array(-left.offset, np.float64),
                         kernel_array(location, np.float64), kernel_array(dimensions_hwl, np.float64),
                         kernel_array(rotation_y, np.float64), float(edge_margin_px), float(min_incidence_cos))


def photometric_cost(left_img: RowImage, right_img: RowImage, uv_px: np.ndarray, dz_m: np.ndarray,
                     mask: np.ndarray, z_candidates_m: np.ndarray, stereo: RectifiedStereo,
                     min_pixels: int = 1, min_depth_m: float = 0.5,
                     left_values: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Mean SSD over RGB for each object and candidate depth.

    left_img, right_img: the images (see :func:`row_image`). uv_px: (N, P, 2) left
    pixels; dz_m: (N, P) depth of each pixel relative to the object's depth; mask: (N, P);
    z_candidates_m: (N, K) object depths. left_values: optional (N, P, 3) left samples (reused
    between calls). Returns cost (N, K) float64 (inf where fewer than ``min_pixels`` pixels land
    inside the right image or a pixel would be nearer than ``min_depth_m``) and count (N, K) int.
    """
    if left_values is None:
        left_values, _ = bilinear_sample(left_img, uv_px[..., 0], uv_px[..., 1])
    total, count = ssd_sums(kernel_array(right_img.pixels, np.float32), right_img.row0,
                            *warp_coefficients(uv_px, dz_m, mask, stereo), kernel_array(mask, np.bool_),
                            kernel_array(z_candidates_m, np.float32), kernel_array(left_values, np.float32))
    cost = total / np.maximum(count, 1)
    # the nearest pixel of a candidate is its depth plus the smallest offset of the object
    min_dz = np.min(np.where(mask, dz_m, np.inf), axis=1, initial=np.inf)
    too_near = z_candidates_m + np.where(np.isfinite(min_dz), min_dz, 0.0)[:, None] < min_depth_m
    return np.where((count >= max(min_pixels, 1)) & ~too_near, cost, np.inf), count


def _parabola_offset(c_minus: np.ndarray, c0: np.ndarray, c_plus: np.ndarray) -> np.ndarray:
    """Vertex of the parabola through (-1, c-), (0, c0), (1, c+), in steps, clamped to [-0.5, 0.5]."""
    denom = c_minus - 2 * c0 + c_plus
    with np.errstate(divide="ignore", invalid="ignore"):
        off = 0.5 * (c_minus - c_plus) / denom
    ok = np.isfinite(off) & (denom > 0)
    return np.where(ok, np.clip(off, -0.5, 0.5), 0.0)


def search_depth(left_img: RowImage | None, right_img: RowImage, uv_px: np.ndarray, dz_m: np.ndarray,
                 mask: np.ndarray, z_start_m: np.ndarray, stereo: RectifiedStereo,
                 options: AlignmentOptions = AlignmentOptions(),
                 left_values: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Coarse grid, fine grid, then sub-step refinement of each object's depth.

    Arguments as :func:`photometric_cost`; z_start_m: (N,) metres; left_values: optional (N, P, 3)
    left samples at ``uv_px`` (then ``left_img`` is not used). Returns depth (N,) metres
    (``z_start_m`` where no candidate could be scored) and the best fine cost (N,).
    """
    n = uv_px.shape[0]
    z_start = np.asarray(z_start_m, dtype=np.float64)
    rows = np.arange(n)
    coarse = z_start[:, None] + options.coarse_step_m * (np.arange(options.coarse_count) - options.coarse_count // 2)
    # The coarse stage scores every k-th pixel of the grid, the fine stage all; each stage warps only
    # the pixels in use (compact_pixels: the same values without the grid's padding).
    k = max(int(options.coarse_pixel_stride), 1)
    stages = []
    for stride in (k, 1):
        if left_values is None:
            m, uv, dz = compact_pixels(mask[:, ::stride], uv_px[:, ::stride], dz_m[:, ::stride])
            lv, _ = bilinear_sample(left_img, uv[..., 0], uv[..., 1])
        else:
            m, uv, dz, lv = compact_pixels(mask[:, ::stride], uv_px[:, ::stride], dz_m[:, ::stride],
                                           left_values[:, ::stride])
        stages.append((uv, dz, m, dict(min_pixels=max(options.min_pixels // stride, 1),
                                       min_depth_m=options.min_depth_m, left_values=lv)))
    (uv_c, dz_c, m_c, kw_c), (uv_f, dz_f, m_f, kw_f) = stages
    cost_c, _ = photometric_cost(left_img, right_img, uv_c, dz_c, m_c, coarse, stereo, **kw_c)
    best_c = coarse[rows, np.argmin(cost_c, axis=1)]
    fine = best_c[:, None] + options.fine_step_m * (np.arange(options.fine_count) - options.fine_count // 2)
    cost_f, _ = photometric_cost(left_img, right_img, uv_f, dz_f, m_f, fine, stereo, **kw_f)
    j = np.argmin(cost_f, axis=1)
    depth = fine[rows, j]
    best = cost_f[rows, j]
    if options.subpixel == "parabola":
        interior = (j > 0) & (j < options.fine_count - 1)
        jm, jp = np.clip(j - 1, 0, None), np.clip(j + 1, None, options.fine_count - 1)
        off = _parabola_offset(cost_f[rows, jm], best, cost_f[rows, jp])
        depth = depth + np.where(interior & np.isfinite(cost_f[rows, jm]) & np.isfinite(cost_f[rows, jp]),
                                 off * options.fine_step_m, 0.0)
    elif options.subpixel != "none":
        raise ValueError(f"unknown subpixel method {options.subpixel!r}")
    scored = np.isfinite(best)
    return np.where(scored, depth, z_start), best


def align_boxes(left_rgb: np.ndarray, right_rgb: np.ndarray, stereo: RectifiedStereo,
                location: np.ndarray, dimensions_hwl: np.ndarray, rotation_y: np.ndarray,
                boxes_left: np.ndarray, boundary_u: np.ndarray, *, z_start_m: np.ndarray | None = None,
                options: AlignmentOptions = AlignmentOptions()) -> AlignmentResult:
    """Align the depth of N coarse 3D boxes to the stereo images.

    left_rgb, right_rgb: (H, W, 3) uint8 RGB images. location: (N, 3) bottom centres
    in ``rect`` of the coarse boxes; dimensions_hwl: (N, 3); rotation_y: (N,); boxes_left: (N, 4)
    left-image pixels; boundary_u: (N, 2) left-image pixels (NaN = use the box edges).
    z_start_m: (N,) optional depth to start the search from (default: the coarse box's z; the
    per-pixel offsets always come from the coarse box's own shape and pose).
    """
    check_shape(left_rgb, ("H", "W", 3), "left_rgb")
    if np.shape(left_rgb) != np.shape(right_rgb):
        raise ShapeError(f"left and right images differ in size: {np.shape(left_rgb)} vs {np.shape(right_rgb)}")
    loc = np.asarray(location, dtype=np.float64)
    check_shape(loc, ("N", 3), "location")
    n = loc.shape[0]
    h, w = left_rgb.shape[:2]
    uv, mask = valid_region_pixels(boxes_left, boundary_u, (w, h), options.max_pixels)
    # Only the rows the valid regions span are converted (the right image's rows differ from
    # the left's by a fraction of a pixel for KITTI's P2/P3; a margin covers it). The front-surface
    # refinement's grey bands come from the same rows (its patches need a few more).
    front = options.surface == "front"
    margin = max(_ROW_MARGIN, grey_margin(options.front)) if front else _ROW_MARGIN
    if mask.any():
        v_used = uv[..., 1][mask]
        rows = (int(v_used.min()) - margin, int(v_used.max()) + margin + 1)
    else:
        rows = (0, 2)
    # the left image is read only at the grid's integer pixels (bilinear there is the pixel itself):
    # gathered straight from it, no band converted
    left_values = np.asarray(left_rgb)[uv[..., 1].astype(np.int64), uv[..., 0].astype(np.int64)].astype(np.float32)
    right_img = row_image(right_rgb, rows)
    depth_px, hit = ray_box_depth(uv, mask, stereo, loc, dimensions_hwl, rotation_y,
                                  options.edge_margin_px, options.min_incidence_cos)
    dz = np.where(hit, depth_px - loc[:, 2:3], 0.0)
    n_pixels = hit.sum(axis=1)
    start = loc[:, 2] if z_start_m is None else np.asarray(z_start_m, dtype=np.float64)
    check_shape(start, (n,), "z_start_m")
    enough = (n_pixels >= options.min_pixels) & np.isfinite(start)
    depth = start.copy()
    cost = np.full(n, np.inf)
    if front:
        grey = (None, grey_of(right_img.pixels), right_img.row0)
    elif options.surface != "box":
        raise ValueError(f"unknown surface model {options.surface!r}")
    # objects in groups: the (objects, candidates, pixels[, patch]) arrays of a frame with many
    # large boxes would otherwise take gigabytes
    for sel in np.array_split(np.flatnonzero(enough), max(1, -(-int(enough.sum()) // _OBJECTS_PER_BATCH))):
        if not sel.size:
            continue
        d, c = search_depth(None, right_img, uv[sel], dz[sel], hit[sel], start[sel], stereo, options,
                            left_values=left_values[sel])
        if front:
            d = np.where(np.isfinite(c), front_surface_depth(left_rgb, right_rgb, uv[sel], dz[sel], hit[sel], d,
                                                             stereo, options.front, grey=grey).depth_m, d)
        depth[sel] = d
        cost[sel] = c
    aligned = enough & np.isfinite(cost)
    status = np.where(aligned, ALIGN_OK, ALIGN_TOO_FEW_PIXELS).astype(str)
    return AlignmentResult(depth_m=np.where(aligned, depth, start), aligned=aligned, status=status,
                           n_pixels=n_pixels, cost=cost)
