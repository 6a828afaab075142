"""Exact overlaps of 2D boxes, rotated bird's-eye-view rectangles and KITTI 3D boxes, as (N, M) matrices.

Conventions (KITTI's, see :mod:`geometry.boxes3d`):

- 2D boxes: ``(x1, y1, x2, y2)`` pixels. The overlap is computed as the KITTI devkit does it
  (``imageBoxOverlap``): no ``+1`` on widths, zero when the boxes only touch.
- BEV boxes: ``(x, z, l, w, ry)`` in the ``rect`` frame, metres and radians; ``l`` lies along the
  heading. Corner k is ``R(ry) @ (l/2 * sx_k, w/2 * sz_k)`` with ``R = [[cos, sin], [-sin, cos]]``
  acting on ``(x, z)``, exactly the devkit's ``toPolygon``.
- 3D boxes: ``(x, y, z, h, w, l, ry)`` with ``(x, y, z)`` the bottom centre; the box spans
  ``y - h .. y`` (y points down).

The rotated-rectangle intersection is exact (up to float64 rounding): the intersection of two
convex quadrilaterals is the convex polygon whose vertices are the corners of each box inside the
other plus the crossings of their edges; those points are ordered by angle around their mean and
the shoelace formula gives the area. Everything is vectorised over pairs of boxes.
"""

from __future__ import annotations

import numpy as np

from geometry.shapes import check_shape

# Corner signs along (l, w), in the devkit's toPolygon order.
_SL = np.array([1.0, 1.0, -1.0, -1.0])
_SW = np.array([1.0, -1.0, -1.0, 1.0])
# Slack (metres, relative to the box size) when testing whether a corner lies inside the other
# box: corners exactly on an edge (identical or flush boxes) must count as inside.
_INSIDE_RTOL = 1e-9
# Pairs are processed in chunks of this many to bound the (P, 24, 2) temporaries.
_PAIR_CHUNK = 65536


def bev_corners(boxes_bev: np.ndarray) -> np.ndarray:
    """(N, 5) BEV boxes (x, z, l, w, ry) -> (N, 4, 2) corners (x, z) in ``rect``, devkit order."""
    boxes_bev = np.asarray(boxes_bev, dtype=np.float64)
    check_shape(boxes_bev, ("N", 5), "boxes_bev")
    x, z, l, w, ry = (boxes_bev[:, k:k + 1] for k in range(5))
    # |l|, |w|: KITTI DontCare rows carry dimensions -1; the devkit's polygon is then the same
    # square, so use magnitudes to keep one winding for every box.
    px, pz = np.abs(l) / 2 * _SL, np.abs(w) / 2 * _SW
    c, s = np.cos(ry), np.sin(ry)
    return np.stack([c * px + s * pz + x, -s * px + c * pz + z], axis=-1)


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def _inside_box(points: np.ndarray, boxes_bev: np.ndarray) -> np.ndarray:
    """(P, K, 2) points, (P, 5) boxes -> (P, K) bool, point inside (or on the edge of) its box."""
    c, s = np.cos(boxes_bev[:, 4]), np.sin(boxes_bev[:, 4])
    dx = points[..., 0] - boxes_bev[:, None, 0]
    dz = points[..., 1] - boxes_bev[:, None, 1]
    # Coordinates along the box's length and width axes (inverse of the corner rotation).
    along_l = c[:, None] * dx - s[:, None] * dz
    along_w = s[:, None] * dx + c[:, None] * dz
    half_l = np.abs(boxes_bev[:, 2]) / 2
    half_w = np.abs(boxes_bev[:, 3]) / 2
    slack = _INSIDE_RTOL * (1.0 + half_l + half_w)
    return ((np.abs(along_l) <= (half_l + slack)[:, None])
            & (np.abs(along_w) <= (half_w + slack)[:, None]))


def _intersection_area_chunk(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    ca, cb = bev_corners(a), bev_corners(b)  # (P, 4, 2)
    p = a.shape[0]
    a_in_b = _inside_box(ca, b)
    b_in_a = _inside_box(cb, a)
    # Edge i of a runs from corner i to corner i+1; all 16 edge pairs at once.
    a0, a1 = ca, np.roll(ca, -1, axis=1)
    b0, b1 = cb, np.roll(cb, -1, axis=1)
    r = (a1 - a0)[:, :, None, :]  # (P, 4, 1, 2)
    q = (b1 - b0)[:, None, :, :]  # (P, 1, 4, 2)
    d = b0[:, None, :, :] - a0[:, :, None, :]  # (P, 4, 4, 2)
    denom = _cross(r, q)  # (P, 4, 4)
    len_r = np.hypot(r[..., 0], r[..., 1])
    len_q = np.hypot(q[..., 0], q[..., 1])
    # Parallel (or degenerate) edges contribute no crossing point: their overlap, if any, is
    # already represented by the corners found inside the other box.
    nonpar = np.abs(denom) > 1e-12 * len_r * len_q
    safe = np.where(nonpar, denom, 1.0)
    t = _cross(d, q) / safe
    u = _cross(d, r) / safe
    eps = 1e-12
    hit = nonpar & (t >= -eps) & (t <= 1 + eps) & (u >= -eps) & (u <= 1 + eps)
    cross_pts = a0[:, :, None, :] + t[..., None] * r  # (P, 4, 4, 2)
    pts = np.concatenate([ca, cb, cross_pts.reshape(p, 16, 2)], axis=1)  # (P, 24, 2)
    valid = np.concatenate([a_in_b, b_in_a, hit.reshape(p, 16)], axis=1)  # (P, 24)
    count = valid.sum(axis=1)
    w = valid.astype(np.float64)
    centre = (pts * w[..., None]).sum(axis=1) / np.maximum(count, 1)[:, None]
    ang = np.arctan2(pts[..., 1] - centre[:, None, 1], pts[..., 0] - centre[:, None, 0])
    ang = np.where(valid, ang, np.inf)  # invalid points sort last
    order = np.argsort(ang, axis=1, kind="stable")
    sorted_pts = np.take_along_axis(pts, order[..., None], axis=1)
    # Replace the trailing invalid slots with the last valid vertex: repeated vertices add zero
    # area, and the closing edge from the last slot back to slot 0 is then the polygon's own.
    last = np.take_along_axis(sorted_pts, np.maximum(count - 1, 0)[:, None, None].repeat(2, axis=2), axis=1)
    slot = np.arange(pts.shape[1])[None, :]
    sorted_pts = np.where((slot < count[:, None])[..., None], sorted_pts, last)
    nxt = np.roll(sorted_pts, -1, axis=1)
    area = 0.5 * np.abs(_cross(sorted_pts, nxt).sum(axis=1))
    return np.where(count >= 3, area, 0.0)


def bev_intersection_pairs(boxes_a: np.ndarray, boxes_b: np.ndarray) -> np.ndarray:
    """Intersection areas of paired rotated rectangles.

    boxes_a, boxes_b: (P, 5) BEV boxes (x, z, l, w, ry), row i of one paired with row i of the
    other. Returns (P,) float64 areas in square metres.
    """
    a = np.asarray(boxes_a, dtype=np.float64)
    b = np.asarray(boxes_b, dtype=np.float64)
    check_shape(a, ("P", 5), "boxes_a")
    check_shape(b, ("P", 5), "boxes_b")
    if a.shape[0] != b.shape[0]:
        raise ValueError(f"paired boxes need equal counts, got {a.shape[0]} and {b.shape[0]}")
    out = np.zeros(a.shape[0], dtype=np.float64)
    # Boxes whose circumscribed circles are apart cannot intersect: most pairs in a frame.
    reach = (np.hypot(a[:, 2], a[:, 3]) + np.hypot(b[:, 2], b[:, 3])) / 2
    near = np.flatnonzero(np.hypot(a[:, 0] - b[:, 0], a[:, 1] - b[:, 1]) < reach)
    for start in range(0, near.size, _PAIR_CHUNK):
        idx = near[start:start + _PAIR_CHUNK]
        out[idx] = _intersection_area_chunk(a[idx], b[idx])
    return out


def _safe_ratio(num: np.ndarray, den: np.ndarray) -> np.ndarray:
    return np.where(den > 0, num / np.where(den > 0, den, 1.0), 0.0)


def iou2d_pairs(boxes_a: np.ndarray, boxes_b: np.ndarray, criterion: int = -1) -> np.ndarray:
    """Overlap of paired 2D boxes (P, 4) x1 y1 x2 y2 pixels -> (P,).

    criterion -1: intersection over union; 0: over the area of ``boxes_a``; 1: over ``boxes_b``
    (the devkit uses 0 with a = detection, b = DontCare region).
    """
    a = np.asarray(boxes_a, dtype=np.float64)
    b = np.asarray(boxes_b, dtype=np.float64)
    check_shape(a, ("P", 4), "boxes_a")
    check_shape(b, ("P", 4), "boxes_b")
    iw = np.minimum(a[:, 2], b[:, 2]) - np.maximum(a[:, 0], b[:, 0])
    ih = np.minimum(a[:, 3], b[:, 3]) - np.maximum(a[:, 1], b[:, 1])
    inter = np.where((iw > 0) & (ih > 0), iw * ih, 0.0)
    area_a = (a[:, 2] - a[:, 0]) * (a[:, 3] - a[:, 1])
    area_b = (b[:, 2] - b[:, 0]) * (b[:, 3] - b[:, 1])
    return _overlap(inter, area_a, area_b, criterion)


def _overlap(inter: np.ndarray, size_a: np.ndarray, size_b: np.ndarray, criterion: int) -> np.ndarray:
    if criterion == -1:
        den = size_a + size_b - inter
    elif criterion == 0:
        den = size_a
    elif criterion == 1:
        den = size_b
    else:
        raise ValueError(f"criterion must be -1, 0 or 1, got {criterion}")
    return np.where(inter > 0, _safe_ratio(inter, den), 0.0)


def bev_iou_pairs(boxes_a: np.ndarray, boxes_b: np.ndarray, criterion: int = -1) -> np.ndarray:
    """Overlap of paired BEV boxes (P, 5) (x, z, l, w, ry) -> (P,); criterion as :func:`iou2d_pairs`."""
    a = np.asarray(boxes_a, dtype=np.float64)
    b = np.asarray(boxes_b, dtype=np.float64)
    inter = bev_intersection_pairs(a, b)
    return _overlap(inter, np.abs(a[:, 2] * a[:, 3]), np.abs(b[:, 2] * b[:, 3]), criterion)


def iou3d_pairs(boxes_a: np.ndarray, boxes_b: np.ndarray, criterion: int = -1) -> np.ndarray:
    """Overlap of paired 3D boxes (P, 7) (x, y, z, h, w, l, ry), bottom centres in ``rect``.

    The intersection volume is the BEV intersection area times the overlap of the vertical
    extents ``[y - h, y]``. criterion as :func:`iou2d_pairs`. Returns (P,) float64.
    """
    a = np.asarray(boxes_a, dtype=np.float64)
    b = np.asarray(boxes_b, dtype=np.float64)
    check_shape(a, ("P", 7), "boxes_a")
    check_shape(b, ("P", 7), "boxes_b")
    ha, hb = np.abs(a[:, 3]), np.abs(b[:, 3])
    dy = np.minimum(a[:, 1], b[:, 1]) - np.maximum(a[:, 1] - ha, b[:, 1] - hb)
    inter = np.zeros(a.shape[0], dtype=np.float64)
    overlapping = np.flatnonzero(dy > 0)
    if overlapping.size:
        inter[overlapping] = bev_intersection_pairs(
            bev_from_box3d(a[overlapping]), bev_from_box3d(b[overlapping])) * dy[overlapping]
    vol_a = np.abs(a[:, 3] * a[:, 4] * a[:, 5])
    vol_b = np.abs(b[:, 3] * b[:, 4] * b[:, 5])
    return _overlap(inter, vol_a, vol_b, criterion)


def bev_from_box3d(boxes_3d: np.ndarray) -> np.ndarray:
    """(N, 7) (x, y, z, h, w, l, ry) -> (N, 5) (x, z, l, w, ry)."""
    boxes_3d = np.asarray(boxes_3d, dtype=np.float64)
    check_shape(boxes_3d, ("N", 7), "boxes_3d")
    return boxes_3d[:, [0, 2, 5, 4, 6]]


def _all_pairs(n: int, m: int) -> tuple[np.ndarray, np.ndarray]:
    ia, ib = np.meshgrid(np.arange(n), np.arange(m), indexing="ij")
    return ia.ravel(), ib.ravel()


def iou2d_matrix(boxes_a: np.ndarray, boxes_b: np.ndarray, criterion: int = -1) -> np.ndarray:
    """(N, 4) and (M, 4) 2D boxes -> (N, M) overlaps."""
    a = np.asarray(boxes_a, dtype=np.float64).reshape(-1, 4)
    b = np.asarray(boxes_b, dtype=np.float64).reshape(-1, 4)
    ia, ib = _all_pairs(len(a), len(b))
    return iou2d_pairs(a[ia], b[ib], criterion).reshape(len(a), len(b))


def bev_iou_matrix(boxes_a: np.ndarray, boxes_b: np.ndarray, criterion: int = -1) -> np.ndarray:
    """(N, 5) and (M, 5) BEV boxes (x, z, l, w, ry) -> (N, M) overlaps."""
    a = np.asarray(boxes_a, dtype=np.float64).reshape(-1, 5)
    b = np.asarray(boxes_b, dtype=np.float64).reshape(-1, 5)
    ia, ib = _all_pairs(len(a), len(b))
    return bev_iou_pairs(a[ia], b[ib], criterion).reshape(len(a), len(b))


def iou3d_matrix(boxes_a: np.ndarray, boxes_b: np.ndarray, criterion: int = -1) -> np.ndarray:
    """(N, 7) and (M, 7) 3D boxes (x, y, z, h, w, l, ry) -> (N, M) overlaps."""
    a = np.asarray(boxes_a, dtype=np.float64).reshape(-1, 7)
    b = np.asarray(boxes_b, dtype=np.float64).reshape(-1, 7)
    ia, ib = _all_pairs(len(a), len(b))
    return iou3d_pairs(a[ia], b[ib], criterion).reshape(len(a), len(b))


def greedy_match(iou: np.ndarray, scores: np.ndarray, min_iou: float) -> np.ndarray:
    """(N, M) overlaps, (N,) scores -> (N,) the column each row is matched to, -1 for none.

    Greedy in descending score (stable): each row takes the free column of highest overlap if that
    overlap is at least ``min_iou``; a column serves one row at most."""
    match = np.full(iou.shape[0], -1, dtype=np.int64)
    if iou.shape[0] == 0 or iou.shape[1] == 0:
        return match
    taken = np.zeros(iou.shape[1], dtype=bool)
    for i in np.argsort(-np.asarray(scores), kind="stable"):  # greedy: each step depends on the previous ones
        cand = np.where(taken, -1.0, iou[i])
        j = int(np.argmax(cand))
        if cand[j] >= min_iou:
            match[i] = j
            taken[j] = True
    return match
