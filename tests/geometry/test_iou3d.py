"""Rotated-rectangle, BEV and 3D overlaps: hand-computed cases and a brute-force area check."""

from __future__ import annotations

import numpy as np
import pytest

from geometry.boxes3d import corners_from_boxes
from geometry.errors import ShapeError
from geometry.iou3d import (bev_corners, bev_intersection_pairs, bev_iou_matrix, bev_iou_pairs,
                            iou2d_matrix, iou2d_pairs, iou3d_matrix)


def bev(x, z, l, w, ry):
    return np.array([[x, z, l, w, ry]], dtype=np.float64)


def box3d(x, y, z, h, w, l, ry):
    return np.array([[x, y, z, h, w, l, ry]], dtype=np.float64)


def test_square_and_its_45_degree_rotation():
    # Intersection of a square of side s with itself turned 45 degrees: a regular octagon of area
    # 2 s^2 (sqrt 2 - 1); IoU = 8(sqrt2-1) / (8 - 8(sqrt2-1)) = sqrt(2)/2 for s = 2.
    iou = bev_iou_matrix(bev(3.0, 10.0, 2.0, 2.0, 0.0), bev(3.0, 10.0, 2.0, 2.0, np.pi / 4))
    assert iou[0, 0] == pytest.approx(np.sqrt(2.0) / 2.0, abs=1e-12)
    inter = bev_intersection_pairs(bev(3.0, 10.0, 2.0, 2.0, 0.0), bev(3.0, 10.0, 2.0, 2.0, np.pi / 4))
    assert inter[0] == pytest.approx(8.0 * (np.sqrt(2.0) - 1.0), abs=1e-12)


def test_shift_along_length():
    # 4 x 2 box moved 1 m along its length (ry = 0: along x): intersection 3 x 2 = 6, union 10.
    assert bev_iou_matrix(bev(0, 10, 4, 2, 0), bev(1, 10, 4, 2, 0))[0, 0] == pytest.approx(0.6, abs=1e-12)
    # Same with the boxes turned 90 degrees and moved along z (their length is then along z).
    assert bev_iou_matrix(bev(0, 10, 4, 2, np.pi / 2), bev(0, 11, 4, 2, np.pi / 2))[0, 0] == pytest.approx(0.6)


def test_same_centre_quarter_turn():
    # 4 x 2 and its 90-degree rotation share a 2 x 2 square: 4 / (8 + 8 - 4) = 1/3.
    assert bev_iou_matrix(bev(5, 7, 4, 2, 0.3), bev(5, 7, 4, 2, 0.3 + np.pi / 2))[0, 0] == pytest.approx(1 / 3)


def test_identical_disjoint_touching_contained():
    a = bev(1.0, 20.0, 3.9, 1.6, 0.7)
    assert bev_iou_matrix(a, a)[0, 0] == pytest.approx(1.0, abs=1e-12)
    assert bev_iou_matrix(a, bev(30.0, 20.0, 3.9, 1.6, 0.7))[0, 0] == 0.0
    # Flush along an edge: zero area.
    assert bev_iou_matrix(bev(0, 10, 4, 2, 0), bev(4, 10, 4, 2, 0))[0, 0] == pytest.approx(0.0, abs=1e-12)
    # A 1 x 1 box inside a 4 x 2 box, rotated: IoU = 1 / 8.
    assert bev_iou_matrix(bev(0, 10, 4, 2, 0.2), bev(0.3, 10.1, 1, 1, 1.0))[0, 0] == pytest.approx(1 / 8)


def test_3d_iou_height_overlap():
    # Shift 1 m along the length and 0.5 m down; h = 1.5: vertical overlap 1.0,
    # intersection 3 * 2 * 1 = 6, volumes 12: IoU = 6 / 18.
    a = box3d(0.0, 1.5, 10.0, 1.5, 2.0, 4.0, 0.0)
    b = box3d(1.0, 2.0, 10.0, 1.5, 2.0, 4.0, 0.0)
    assert iou3d_matrix(a, b)[0, 0] == pytest.approx(1 / 3, abs=1e-12)
    # Boxes stacked on top of each other (y is the bottom, y - h the top) do not intersect.
    c = box3d(0.0, 0.0, 10.0, 1.5, 2.0, 4.0, 0.0)
    assert iou3d_matrix(a, c)[0, 0] == 0.0
    # Same footprint, half the height: 1/2.
    d = box3d(0.0, 1.5, 10.0, 0.75, 2.0, 4.0, 0.0)
    assert iou3d_matrix(a, d)[0, 0] == pytest.approx(0.5)


def test_2d_overlap_devkit_conventions():
    a = np.array([[100.0, 50.0, 200.0, 100.0]])
    shifted = a + [10.0, 0.0, 10.0, 0.0]  # 90 x 50 overlap: 4500 / (10000 - 4500)
    assert iou2d_matrix(a, shifted)[0, 0] == pytest.approx(4500 / 5500)
    # criterion 0: share of box a inside b (the devkit's DontCare test).
    inner = np.array([[120.0, 60.0, 140.0, 80.0]])
    assert iou2d_pairs(inner, a, 0)[0] == pytest.approx(1.0)
    assert iou2d_pairs(a, inner, 0)[0] == pytest.approx(400 / 5000)
    assert iou2d_matrix(a, a + [100.0, 0, 100.0, 0])[0, 0] == 0.0  # touching


def _brute_force_area(a: np.ndarray, b: np.ndarray, n: int) -> float:
    """Intersection area of two BEV boxes by midpoint sampling of an n x n grid over box a's
    bounding square; corners from the 3D-box module, inside test by edge cross products."""
    def corners(box):
        x, z, l, w, ry = box
        c = corners_from_boxes(np.array([[x, 0.0, z]]), np.array([[1.0, w, l]]), np.array([ry]))[0, :4]
        return c[:, [0, 2]]

    ca, cb = corners(a), corners(b)
    lo, hi = ca.min(axis=0), ca.max(axis=0)
    u = (np.arange(n) + 0.5) / n
    gx, gz = np.meshgrid(lo[0] + u * (hi[0] - lo[0]), lo[1] + u * (hi[1] - lo[1]), indexing="ij")
    pts = np.stack([gx.ravel(), gz.ravel()], axis=1)

    def inside(poly):
        e = np.roll(poly, -1, axis=0) - poly
        d = pts[:, None, :] - poly[None, :, :]
        cr = e[None, :, 0] * d[..., 1] - e[None, :, 1] * d[..., 0]
        return np.all(cr >= 0, axis=1) | np.all(cr <= 0, axis=1)

    cell = (hi[0] - lo[0]) * (hi[1] - lo[1]) / n**2
    return float(np.sum(inside(ca) & inside(cb)) * cell)


def test_random_rotated_boxes_match_brute_force_area():
    rng = np.random.default_rng(7)
    n_pairs = 40
    a = np.column_stack([rng.uniform(-1, 1, n_pairs), rng.uniform(9, 11, n_pairs),
                         rng.uniform(1, 5, n_pairs), rng.uniform(0.5, 2.5, n_pairs),
                         rng.uniform(-np.pi, np.pi, n_pairs)])
    b = np.column_stack([a[:, 0] + rng.uniform(-2, 2, n_pairs), a[:, 1] + rng.uniform(-2, 2, n_pairs),
                         rng.uniform(1, 5, n_pairs), rng.uniform(0.5, 2.5, n_pairs),
                         rng.uniform(-np.pi, np.pi, n_pairs)])
    exact = bev_intersection_pairs(a, b)
    assert np.sum(exact > 0.1) >= 15  # the sample really exercises partial overlaps
    for i in range(n_pairs):
        brute = _brute_force_area(a[i], b[i], 200)
        # midpoint-rule error ~ perimeter x cell size
        assert exact[i] == pytest.approx(brute, abs=0.003 * a[i, 2] * a[i, 3] + 0.002), i
    # IoU is symmetric.
    np.testing.assert_allclose(bev_iou_pairs(a, b), bev_iou_pairs(b, a), atol=1e-12)


def test_corners_follow_devkit_polygon():
    # devkit toPolygon: R = [[cos, sin], [-sin, cos]] applied to (l/2, w/2), (l/2, -w/2), ...
    ry = 0.4
    c = bev_corners(bev(1.0, 2.0, 4.0, 2.0, ry))[0]
    r = np.array([[np.cos(ry), np.sin(ry)], [-np.sin(ry), np.cos(ry)]])
    expect = (r @ np.array([[2, 2, -2, -2], [1, -1, -1, 1]], dtype=float)).T + [1.0, 2.0]
    np.testing.assert_allclose(c, expect, atol=1e-12)
    # and agree with the project's 3D corners (bottom corners 0-3, x and z).
    c3 = corners_from_boxes(np.array([[1.0, 0.0, 2.0]]), np.array([[1.0, 2.0, 4.0]]), np.array([ry]))[0, :4]
    np.testing.assert_allclose(np.sort(c, axis=0), np.sort(c3[:, [0, 2]], axis=0), atol=1e-12)


def test_matrix_shapes_and_errors():
    rng = np.random.default_rng(0)
    a = np.column_stack([rng.uniform(0, 5, 3), rng.uniform(0, 5, 3), np.full(3, 4.0), np.full(3, 2.0), rng.uniform(-3, 3, 3)])
    b = a[:2] + [0.5, 0.0, 0.0, 0.0, 0.1]
    m = bev_iou_matrix(a, b)
    assert m.shape == (3, 2)
    for i in range(3):
        for j in range(2):
            assert m[i, j] == pytest.approx(bev_iou_matrix(a[i:i + 1], b[j:j + 1])[0, 0])
    assert bev_iou_matrix(np.zeros((0, 5)), b).shape == (0, 2)
    assert iou3d_matrix(np.zeros((0, 7)), np.zeros((4, 7))).shape == (0, 4)
    with pytest.raises(ShapeError):
        bev_iou_pairs(np.zeros((2, 4)), np.zeros((2, 4)))


def test_criterion_zero_is_the_share_of_the_first_box():
    small, big = bev(0.3, 10.1, 1.0, 1.0, 1.0), bev(0.0, 10.0, 4.0, 2.0, 0.2)
    assert bev_iou_pairs(small, big, 0)[0] == pytest.approx(1.0)
    assert bev_iou_pairs(big, small, 0)[0] == pytest.approx(1 / 8)
    a = box3d(0.0, 1.5, 10.0, 1.5, 2.0, 4.0, 0.0)
    b = box3d(1.0, 2.0, 10.0, 1.5, 2.0, 4.0, 0.0)
    assert iou3d_matrix(a, b, 0)[0, 0] == pytest.approx(6 / 12)
    # KITTI DontCare placeholder (dims -1 at -1000 m) overlaps nothing.
    dc = box3d(-1000.0, -1000.0, -1000.0, -1.0, -1.0, -1.0, -10.0)
    assert iou3d_matrix(a, dc, 0)[0, 0] == 0.0
