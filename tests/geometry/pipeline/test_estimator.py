"""The batched 3D box estimator on exact and noisy measurements synthesised from known boxes."""

from __future__ import annotations

import numpy as np
import pytest

from geometry.boxes3d import alpha_from_ry, corners_from_boxes, wrap_angle
from geometry.calib import KITTI_P2, KITTI_P3, RectifiedStereo
from geometry.errors import ShapeError
from geometry.pipeline.cameras import camera_offsets
from geometry.pipeline.estimator import (KEYPOINT_CONFLICT, KEYPOINT_GATED, STATUS_INVALID, STATUS_OK, EstimatorOptions,
                                         estimate_boxes)

W, H = 1242, 375
STEREO = RectifiedStereo(KITTI_P2, KITTI_P3)


def random_boxes(rng: np.random.Generator, n: int, z_range=(4.0, 60.0), x_spread=0.45):
    z = rng.uniform(*z_range, n)
    x = rng.uniform(-1, 1, n) * z * x_spread
    y = rng.uniform(1.4, 1.9, n)
    hwl = np.stack([rng.uniform(1.3, 1.8, n), rng.uniform(1.5, 1.9, n), rng.uniform(3.2, 4.8, n)], 1)
    ry = rng.uniform(-np.pi, np.pi, n)
    return np.stack([x, y, z], 1), hwl, ry


def measure(loc, hwl, ry, stereo=STEREO, size=(W, H)):
    """What a perfect network sees: projected, clipped boxes; the nearest bottom corner as the
    perspective keypoint when it is strictly inside the box; the true viewpoint."""
    c = corners_from_boxes(loc, hwl, ry)
    hi = np.array([size[0] - 1, size[1] - 1] * 2, dtype=float)
    uvl, uvr = stereo.project_left(c), stereo.project_right(c)
    bl = np.clip(np.concatenate([uvl.min(1), uvl.max(1)], 1), 0, hi)
    br = np.clip(np.concatenate([uvr.min(1), uvr.max(1)], 1), 0, hi)
    n = len(loc)
    k = np.argmin(np.linalg.norm(c[:, :4, [0, 2]] - (-stereo.left_translation)[[0, 2]], axis=2), 1)
    ku = uvl[np.arange(n), k, 0]
    inside = (ku > bl[:, 0] + 3) & (ku < bl[:, 2] - 3)
    return bl, br, np.where(inside, ku, np.nan), np.where(inside, k, -1), alpha_from_ry(ry, loc[:, 0], loc[:, 2])


def solve(bl, br, ku, kc, hwl, alpha, **kw):
    return estimate_boxes(bl, br, ku, kc, hwl, alpha, STEREO, (W, H), **kw)


def test_exact_measurements_recover_every_pose() -> None:
    rng = np.random.default_rng(0)
    loc, hwl, ry = random_boxes(rng, 600)
    bl, br, ku, kc, alpha = measure(loc, hwl, ry)
    est = solve(bl, br, ku, kc, hwl, alpha)
    # the sample covers every viewpoint, every keypoint corner, no keypoint, and truncation
    assert set(np.unique(kc)) == {-1, 0, 1, 2, 3}
    truncated = ~est.used[:, :6].all(axis=1)
    assert truncated.sum() >= 20
    assert np.histogram(wrap_angle(alpha), bins=8, range=(-np.pi, np.pi))[0].min() > 30
    assert np.all(est.status == STATUS_OK), np.unique(est.reason)
    pos_err = np.linalg.norm(est.location - loc, axis=1)
    yaw_err = np.abs(wrap_angle(est.rotation_y - ry))
    assert pos_err.max() < 1e-3
    assert yaw_err.max() < 1e-4
    assert pos_err[truncated].max() < 1e-3
    np.testing.assert_allclose(est.corners, corners_from_boxes(loc, hwl, ry), atol=2e-3)
    np.testing.assert_allclose(wrap_angle(est.alpha - alpha), 0, atol=1e-4)


def test_keypoint_corner_fixes_the_edge_correspondences() -> None:
    """With a keypoint the left edge is corner k+1 and the right edge k-1: pass a wrong corner and
    the fit is worse (the keypoint slot then measures the wrong corner)."""
    rng = np.random.default_rng(1)
    loc, hwl, ry = random_boxes(rng, 200, z_range=(6, 25))
    bl, br, ku, kc, alpha = measure(loc, hwl, ry)
    has = kc >= 0
    good = solve(bl[has], br[has], ku[has], kc[has], hwl[has], alpha[has])
    unchecked = EstimatorOptions(keypoint_conflict_px=np.inf)
    wrong = solve(bl[has], br[has], ku[has], (kc[has] + 2) % 4, hwl[has], alpha[has], options=unchecked)
    assert np.all(good.has_keypoint) and not good.keypoint_conflict.any()
    assert np.median(good.rms_px) < 1e-6
    assert np.median(wrong.rms_px) > 0.5


def test_a_keypoint_that_contradicts_the_boxes_is_dropped() -> None:
    """A wrong corner (or a keypoint far from its corner) pulls the box off its own edges: the
    conflict check solves those objects without it and recovers the pose from boxes and viewpoint."""
    rng = np.random.default_rng(1)
    loc, hwl, ry = random_boxes(rng, 200, z_range=(6, 25))
    bl, br, ku, kc, alpha = measure(loc, hwl, ry)
    has = kc >= 0
    loc, hwl, bl, br, ku, kc, alpha = (a[has] for a in (loc, hwl, bl, br, ku, kc, alpha))
    # the neighbouring corner (the opposite one, k + 2, gives the same edges: a 180 degree twin)
    unchecked = solve(bl, br, ku, (kc + 1) % 4, hwl, alpha, options=EstimatorOptions(keypoint_conflict_px=np.inf))
    checked = solve(bl, br, ku, (kc + 1) % 4, hwl, alpha)
    assert checked.keypoint_conflict.mean() > 0.85
    assert not checked.has_keypoint[checked.keypoint_conflict].any()
    assert np.all(checked.reason[checked.keypoint_conflict] == KEYPOINT_CONFLICT)
    assert np.all(checked.status == STATUS_OK)
    err_unchecked = np.abs(unchecked.location[:, 2] - loc[:, 2])
    err_checked = np.abs(checked.location[:, 2] - loc[:, 2])
    assert np.median(err_unchecked) > 1.0 and np.median(err_checked) < 1e-3
    # the right corner at the wrong place: 25 % of the box width off
    off = ku + 0.25 * (bl[:, 2] - bl[:, 0])
    assert solve(bl, br, off, kc, hwl, alpha).keypoint_conflict.mean() > 0.5


def test_a_low_keypoint_score_counts_as_none() -> None:
    rng = np.random.default_rng(7)
    loc, hwl, ry = random_boxes(rng, 40, z_range=(6, 25))
    bl, br, ku, kc, alpha = measure(loc, hwl, ry)
    score = np.where(np.arange(40) % 2 == 0, 0.05, 0.9)
    score[0] = np.nan  # unknown (a graph without the output): not gated
    est = solve(bl, br, ku, kc, hwl, alpha, keypoint_score=score)
    plain = solve(bl, br, ku, kc, hwl, alpha)
    low = score < EstimatorOptions().keypoint_min_score
    assert not est.has_keypoint[low].any()
    assert all(r == KEYPOINT_GATED for r in est.reason[low & plain.has_keypoint])
    np.testing.assert_array_equal(est.has_keypoint[~low], plain.has_keypoint[~low])
    assert est.has_keypoint[0] == plain.has_keypoint[0] and plain.has_keypoint[low].any()


@pytest.mark.parametrize("noise_px", [1.0, 2.0])
def test_right_box_reduces_depth_error(noise_px: float) -> None:
    """Same box noise, exact dimensions: the right box's disparity cuts the median depth error by
    about a fifth (measured 0.068 vs 0.088 m at 1 px, 0.135 vs 0.176 m at 2 px over 5-30 m).
    (With dimension errors of several percent both are dominated by them: see docs/GEOMETRY.md.)"""
    rng = np.random.default_rng(2)
    loc, hwl, ry = random_boxes(rng, 400, z_range=(5, 30))
    bl, br, ku, kc, alpha = measure(loc, hwl, ry)
    noise = np.random.default_rng(9)
    bl = bl + noise.normal(0, noise_px, bl.shape)
    br = br + noise.normal(0, noise_px, br.shape)
    ku = ku + noise.normal(0, noise_px, ku.shape)
    stereo = solve(bl, br, ku, kc, hwl, alpha)
    mono = solve(bl, br, ku, kc, hwl, alpha, options=EstimatorOptions(use_right_box=False))
    ok = (stereo.status == STATUS_OK) & (mono.status == STATUS_OK)
    assert ok.mean() > 0.95
    err_stereo = np.median(np.abs(stereo.location[ok, 2] - loc[ok, 2]))
    err_mono = np.median(np.abs(mono.location[ok, 2] - loc[ok, 2]))
    assert err_stereo < 0.85 * err_mono, (err_stereo, err_mono)
    assert not mono.used[:, 4:6].any() and stereo.used[:, 4:6].any()


def test_viewpoint_residual_decides_yaw_without_keypoint() -> None:
    """Rear view (one face): no keypoint, the yaw follows the viewpoint, wrapped across +-pi."""
    loc = np.array([[0.3, 1.6, 15.0], [-0.2, 1.6, 12.0]])
    hwl = np.array([[1.5, 1.6, 4.0], [1.5, 1.6, 4.0]])
    ry = np.array([np.pi / 2, -np.pi / 2])
    bl, br, ku, kc, alpha = measure(loc, hwl, ry)
    assert np.all(kc == -1)
    est = solve(bl, br, ku, kc, hwl, alpha)
    assert np.all(est.status == STATUS_OK)
    assert np.abs(wrap_angle(est.rotation_y - ry)).max() < 1e-4
    # a viewpoint 0.1 rad off pulls the yaw with it (the boxes constrain it only weakly here)
    shifted = solve(bl, br, ku, kc, hwl, alpha + 0.1)
    moved = wrap_angle(shifted.rotation_y - ry)
    assert np.all((moved > 0.01) & (moved < 0.1 + 1e-6)), moved
    # alpha given as its 2 pi alias gives the same answer
    alias = solve(bl, br, ku, kc, hwl, alpha + 2 * np.pi)
    np.testing.assert_allclose(alias.location, est.location, atol=1e-6)


def test_keypoint_at_the_box_edge_counts_as_none() -> None:
    loc, hwl, ry = random_boxes(np.random.default_rng(3), 50, z_range=(8, 20))
    bl, br, ku, kc, alpha = measure(loc, hwl, ry)
    kc = np.where(kc < 0, 0, kc)
    edge = bl[:, 0] + 1.0  # 1 px from the left edge: within the default 2 px margin
    est = solve(bl, br, edge, kc, hwl, alpha)
    assert not est.has_keypoint.any()
    assert not est.used[:, 6].any() and est.use_alpha.all()


def test_truncated_edges_are_dropped() -> None:
    loc = np.array([[-7.0, 1.6, 8.0], [8.0, 1.6, 9.5]])
    hwl = np.array([[1.5, 1.6, 4.0]] * 2)
    ry = np.array([0.3, -0.4])
    bl, br, ku, kc, alpha = measure(loc, hwl, ry)
    est = solve(bl, br, ku, kc, hwl, alpha)
    assert bl[0, 0] == 0 and not est.used[0, 0]
    assert bl[1, 2] == W - 1 and not est.used[1, 2]
    assert est.used[:, 1].all() and est.used[:, 3].all()
    assert np.all(est.status == STATUS_OK)
    assert np.linalg.norm(est.location - loc, axis=1).max() < 1e-3


def test_edges_within_the_official_margins_count_as_truncated() -> None:
    """A regressed edge stops a few pixels short of the border it was cut at: within 20 px (u) and
    10 px (v) of the border it is not a measurement. A car cut by the bottom and right borders
    whose edges stop 8 px / 5 px short is still solved exactly; with 2 px margins it is not."""
    loc = np.array([[3.2, 1.65, 6.5], [-4.5, 1.65, 7.0]])
    hwl = np.array([[1.5, 1.6, 4.0]] * 2)
    ry = np.array([-0.9, 0.6])
    bl, br, ku, kc, alpha = measure(loc, hwl, ry)
    assert bl[0, 3] == H - 1 and bl[1, 0] == 0  # cut by the bottom / the left border
    short_bl, short_br = bl.copy(), br.copy()
    for b in (short_bl, short_br):
        b[:, 3] = np.where(b[:, 3] >= H - 1, H - 1 - 5, b[:, 3])
        b[:, 2] = np.where(b[:, 2] >= W - 1, W - 1 - 8, b[:, 2])
        b[:, 0] = np.where(b[:, 0] <= 0, 8, b[:, 0])
    est = solve(short_bl, short_br, ku, kc, hwl, alpha)
    assert not est.used[0, 3] and not est.used[1, 0] and not est.used[1, 4]
    assert np.all(est.status == STATUS_OK)
    assert np.linalg.norm(est.location - loc, axis=1).max() < 1e-3
    narrow = EstimatorOptions(truncation_margin_u_px=2.0, truncation_margin_v_px=2.0)
    old = solve(short_bl, short_br, ku, kc, hwl, alpha, options=narrow)
    assert np.linalg.norm(old.location - loc, axis=1).min() > 0.1


def test_initial_depth_from_an_edge_seen_in_both_images() -> None:
    """A near car cut by the right border of the left image only: the box centres are half the cut
    apart, the right edges not at all; the initial depth comes from the left edges' disparity."""
    loc = np.array([[4.0, 1.65, 7.5]])  # its right edge is at u = 1279 in the left image, 1218 in the right
    hwl = np.array([[1.5, 1.6, 4.0]])
    ry = np.array([0.2])
    bl, br, ku, kc, alpha = measure(loc, hwl, ry)
    assert bl[0, 2] == W - 1 and br[0, 2] < W - 1 - 20
    start = solve(bl, br, ku, kc, hwl, alpha, options=EstimatorOptions(max_iterations=0, correspondence_passes=0))
    centre_z = STEREO.fx * STEREO.baseline_m / ((bl[0, 0] + bl[0, 2] - br[0, 0] - br[0, 2]) / 2)
    # measured: 9.64 m from the left edges (their corner is not the centre), 11.28 m from the centres
    assert abs(start.location[0, 2] - loc[0, 2]) < 0.6 * abs(centre_z - loc[0, 2])
    est = solve(bl, br, ku, kc, hwl, alpha)
    assert est.status[0] == STATUS_OK and np.linalg.norm(est.location - loc) < 1e-3


def test_fixed_depth_solves_the_rest() -> None:
    rng = np.random.default_rng(4)
    loc, hwl, ry = random_boxes(rng, 100, z_range=(5, 40))
    bl, br, ku, kc, alpha = measure(loc, hwl, ry)
    est = solve(bl, br, ku, kc, hwl, alpha, z_fixed=loc[:, 2])
    assert np.all(est.location[:, 2] == loc[:, 2])
    assert np.linalg.norm(est.location - loc, axis=1).max() < 1e-3
    off = solve(bl, br, ku, kc, hwl, alpha, z_fixed=loc[:, 2] + 0.5)
    np.testing.assert_array_equal(off.location[:, 2], loc[:, 2] + 0.5)


def test_full_projection_matrices_are_used() -> None:
    """Plain intrinsics and KITTI's P2 (with its translation) give different answers for the same
    pixels, each exact for its own camera."""
    plain = RectifiedStereo.from_intrinsics(721.5377, 721.5377, 609.5593, 172.854, 0.5327)
    loc, hwl, ry = random_boxes(np.random.default_rng(5), 50, z_range=(8, 30))
    bl, br, ku, kc, alpha = measure(loc, hwl, ry, stereo=plain)
    own = estimate_boxes(bl, br, ku, kc, hwl, alpha, plain, (W, H))
    kitti = estimate_boxes(bl, br, ku, kc, hwl, alpha, STEREO, (W, H))
    assert np.linalg.norm(own.location - loc, axis=1).max() < 1e-3
    assert np.median(np.linalg.norm(kitti.location - loc, axis=1)) > 0.03
    assert camera_offsets(STEREO)[0].offset[0] != 0


def test_bad_input_is_flagged_per_object() -> None:
    loc, hwl, ry = random_boxes(np.random.default_rng(6), 5, z_range=(8, 20))
    bl, br, ku, kc, alpha = measure(loc, hwl, ry)
    bl[0, 0] = np.nan                  # non-finite
    bl[1, 2] = bl[1, 0] - 1            # empty left box
    hwl = hwl.copy()
    hwl[2, 1] = -1.0                   # negative width
    br[3] = bl[3] + 30                 # right box right of the left one: negative disparity
    est = solve(bl, br, ku, kc, hwl, alpha)
    assert list(est.status[:4]) == [STATUS_INVALID] * 4
    assert "non-finite" in est.reason[0] and "empty left" in est.reason[1]
    assert "dimensions" in est.reason[2] and "disparity" in est.reason[3]
    assert np.all(np.isnan(est.location[:4]))
    assert est.status[4] == STATUS_OK
    with pytest.raises(ShapeError):
        estimate_boxes(bl[:, :3], br, ku, kc, hwl, alpha, STEREO, (W, H))


def test_empty_batch() -> None:
    est = estimate_boxes(np.zeros((0, 4)), np.zeros((0, 4)), np.zeros(0), np.zeros(0, int), np.zeros((0, 3)),
                         np.zeros(0), STEREO, (W, H))
    assert est.location.shape == (0, 3) and est.corners.shape == (0, 8, 3)
