"""The project's one 3D box convention (KITTI's), checked against the devkit's formulas."""

from __future__ import annotations

import numpy as np
import pytest

from geometry.boxes3d import (alpha_from_ry, bottom_from_center, center_from_bottom, corners_from_boxes,
                              matrix_from_ry, ry_from_alpha, wrap_angle)
from geometry.errors import ShapeError


def _devkit_corners(x, y, z, h, w, l, ry):
    """KITTI devkit's computeBox3D (object frame: x along l, y up to -h, z along w)."""
    xc = np.array([l, l, -l, -l, l, l, -l, -l]) / 2
    yc = np.array([0, 0, 0, 0, -h, -h, -h, -h])
    zc = np.array([w, -w, -w, w, w, -w, -w, w]) / 2
    R = np.array([[np.cos(ry), 0, np.sin(ry)], [0, 1, 0], [-np.sin(ry), 0, np.cos(ry)]])
    return (R @ np.stack([xc, yc, zc])).T + [x, y, z]


def test_corners_match_the_devkit() -> None:
    rng = np.random.default_rng(0)
    loc = rng.uniform([-10, 1, 5], [10, 2, 50], (20, 3))
    hwl = rng.uniform([1.3, 1.4, 3.0], [2.0, 1.9, 5.0], (20, 3))
    ry = rng.uniform(-np.pi, np.pi, 20)
    corners = corners_from_boxes(loc, hwl, ry)
    assert corners.shape == (20, 8, 3)
    for i in range(20):
        np.testing.assert_allclose(corners[i], _devkit_corners(*loc[i], *hwl[i], ry[i]), atol=1e-12)
    # bottom corners 0-3 at y, top corners 4-7 at y - h, directly above them
    np.testing.assert_allclose(corners[:, :4, 1], loc[:, 1:2].repeat(4, 1))
    np.testing.assert_allclose(corners[:, 4:, 1], (loc[:, 1] - hwl[:, 0])[:, None].repeat(4, 1))
    np.testing.assert_allclose(corners[:, 4:, [0, 2]], corners[:, :4, [0, 2]])


def test_heading_at_zero_yaw_is_plus_x() -> None:
    c = corners_from_boxes(np.zeros((1, 3)), np.array([[1.5, 1.6, 4.0]]), np.zeros(1))[0]
    assert c[:, 0].max() == pytest.approx(2.0) and c[:, 2].max() == pytest.approx(0.8)
    # ry = -pi/2: the length lies along +z (a car driving away from the camera)
    c = corners_from_boxes(np.zeros((1, 3)), np.array([[1.5, 1.6, 4.0]]), np.array([-np.pi / 2]))[0]
    assert c[:, 2].max() == pytest.approx(2.0) and c[:, 0].max() == pytest.approx(0.8)


def test_corners_check_shapes() -> None:
    with pytest.raises(ShapeError):
        corners_from_boxes(np.zeros((2, 3)), np.ones((3, 3)), np.zeros(2))
    with pytest.raises(ShapeError):
        corners_from_boxes(np.zeros((2, 3)), np.ones((2, 3)), np.zeros(3))
    with pytest.raises(ShapeError):
        corners_from_boxes(np.zeros((2, 2)), np.ones((2, 3)), np.zeros(2))
    assert corners_from_boxes(np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0)).shape == (0, 8, 3)


def test_alpha_ry_round_trip_and_wrap() -> None:
    rng = np.random.default_rng(1)
    ry = rng.uniform(-np.pi, np.pi, 100)
    x, z = rng.uniform(-20, 20, 100), rng.uniform(1, 60, 100)
    alpha = alpha_from_ry(ry, x, z)
    assert np.all((alpha >= -np.pi) & (alpha < np.pi))
    np.testing.assert_allclose(wrap_angle(ry_from_alpha(alpha, x, z) - ry), 0.0, atol=1e-12)
    # straight ahead alpha == ry; to the right (x = z) alpha = ry - pi/4
    assert alpha_from_ry(0.3, 0.0, 10.0) == pytest.approx(0.3)
    assert alpha_from_ry(0.3, 10.0, 10.0) == pytest.approx(0.3 - np.pi / 4)
    np.testing.assert_allclose(wrap_angle([np.pi, -np.pi, 3 * np.pi, 0.5]), [-np.pi, -np.pi, -np.pi, 0.5])


def test_matrix_from_ry_is_a_rotation_about_y() -> None:
    R = matrix_from_ry(np.array([0.0, 0.7, -2.0]))
    assert R.shape == (3, 3, 3)
    np.testing.assert_allclose(R @ R.transpose(0, 2, 1), np.broadcast_to(np.eye(3), (3, 3, 3)), atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(R), 1.0)
    np.testing.assert_allclose(R[:, 1], [[0, 1, 0]] * 3)


def test_centre_and_bottom() -> None:
    bottom = np.array([[1.0, 1.65, 20.0], [0.0, 1.7, 5.0]])
    h = np.array([1.5, 2.0])
    centre = center_from_bottom(bottom, h)
    np.testing.assert_allclose(centre[:, 1], [0.9, 0.7])
    np.testing.assert_allclose(bottom_from_center(centre, h), bottom)
    assert bottom[0, 1] == 1.65  # inputs untouched
