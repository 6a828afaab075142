"""The renderer's geometry: both views are projections of one 3D scene, with surface-bound textures.

The geometry checks use the renderer's per-pixel buffers (depth, object id, surface point) and
an independent ray caster (:func:`trace_rays`, every ray against every box, no culling).
"""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from geometry.calib import KITTI_P2, KITTI_P3
from geometry.synth.raycast import GROUND_ID, WALL_ID, backproject, trace_rays
from geometry.synth.render import render_frame, render_scene
from geometry.synth.scenes import Scene
from geometry.synth.settings import SynthError, SynthSettings

HALF = SynthSettings(image_scale=0.5)


def _project(P: np.ndarray, xyz: np.ndarray) -> np.ndarray:
    uvw = xyz @ P[:, :3].T + P[:, 3]
    return uvw[..., :2] / uvw[..., 2:3]


def test_bodies_reach_every_face_of_their_label_box() -> None:
    """The label is the tight 3D box of the body: the surface points seen from around the car span it."""
    s = HALF
    ext_lo, ext_hi = np.full(3, np.inf), np.full(3, -np.inf)
    for ry in np.linspace(-np.pi, np.pi, 8, endpoint=False):
        scene = Scene.from_boxes([[0.0, 1.65, 9.0], [0.0, 1.65, 9.0]], [[1.5, 1.6, 3.9], [2.2, 1.9, 5.1]],
                                 [ry, ry], types=["Car", "Van"])
        for i, kind in enumerate(("Car", "Van")):
            one = Scene(**{**scene.__dict__, **{k: getattr(scene, k)[i:i + 1] for k in
                                                ("types", "location", "dimensions", "rotation_y", "colour_rgb",
                                                 "texture_key")}})
            frame = render_scene(one, s)
            pts = frame.left_buffers.surface_xyz[frame.left_buffers.object_id == 0].astype(np.float64)
            lo, hi = pts.min(0), pts.max(0)
            if kind == "Car":
                ext_lo, ext_hi = np.minimum(ext_lo, lo), np.maximum(ext_hi, hi)
            # object frame: x length, y down from the bottom, z width; never outside the box
            hwl = one.dimensions[0]
            half = np.array([hwl[2] / 2, 0.0, hwl[1] / 2])
            assert np.all(lo >= [-half[0] - 1e-6, -hwl[0] - 1e-6, -half[2] - 1e-6])
            assert np.all(hi <= [half[0] + 1e-6, 1e-6, half[2] + 1e-6])
    # seen from 8 sides, the car's surface reaches every face of the box to a few centimetres
    np.testing.assert_allclose(ext_lo, [-1.95, -1.5, -0.8], atol=0.05)
    np.testing.assert_allclose(ext_hi, [1.95, 0.0, 0.8], atol=0.05)


def test_renderer_buffers_agree_with_an_independent_ray_caster(frames) -> None:
    frame = frames[0]
    s = SynthSettings()
    rng = np.random.default_rng(0)
    on_obj = np.argwhere(frame.left_buffers.object_id >= 0)
    pick = np.concatenate([on_obj[rng.choice(len(on_obj), 300)],
                           np.stack([rng.integers(0, s.height, 300), rng.integers(0, s.width, 300)], -1)])
    for P, buf in ((s.P2, frame.left_buffers), (s.P3, frame.right_buffers)):
        hits = trace_rays(frame.scene, s, P, pick[:, ::-1].astype(np.float64))
        np.testing.assert_array_equal(hits.object_id, buf.object_id[pick[:, 0], pick[:, 1]])
        np.testing.assert_allclose(hits.depth_m, buf.depth_m[pick[:, 0], pick[:, 1]], rtol=1e-6)
        np.testing.assert_allclose(hits.xyz_in_rect, buf.xyz_in_rect[pick[:, 0], pick[:, 1]], atol=1e-4 * 200)


def test_left_pixel_moved_with_its_depth_lands_on_the_same_surface_point(frames) -> None:
    s = SynthSettings()
    for frame in frames:
        lb = frame.left_buffers
        vs, us = np.nonzero(lb.object_id >= 0)
        sel = np.random.default_rng(1).choice(len(vs), 400)
        uv_left = np.stack([us[sel], vs[sel]], -1).astype(np.float64)
        # the buffers' depth puts the pixel on the surface point the buffers name
        xyz = backproject(s.P2, uv_left, lb.depth_m[vs[sel], us[sel]])
        np.testing.assert_allclose(xyz, lb.xyz_in_rect[vs[sel], us[sel]], atol=2e-3)
        left = trace_rays(frame.scene, s, s.P2, uv_left)
        np.testing.assert_allclose(left.xyz_in_rect, xyz, atol=2e-3)
        # the rays start at the true camera centre: the hit point projects back through the full P2
        np.testing.assert_allclose(_project(KITTI_P2, left.xyz_in_rect), uv_left, atol=1e-6)
        # move it into the right image through P3 and cast the right camera's ray there
        uv_right = _project(s.P3, left.xyz_in_rect)
        right = trace_rays(frame.scene, s, s.P3, uv_right)
        expected_depth = left.xyz_in_rect[:, 2] - (-np.linalg.solve(s.P3[:, :3], s.P3[:, 3]))[2]
        np.testing.assert_allclose(_project(KITTI_P3, right.xyz_in_rect), uv_right, atol=1e-6)
        same = np.abs(right.depth_m - expected_depth) < 1e-6
        # the right ray never passes the point (only an occluder in front can stop it earlier)
        assert np.all(right.depth_m <= expected_depth + 1e-6)
        assert same.mean() > 0.8
        np.testing.assert_array_equal(right.object_id[same], left.object_id[same])
        np.testing.assert_allclose(right.surface_xyz[same], left.surface_xyz[same], atol=1e-6)
        # and the rendered right buffer, at the nearest pixel, shows the same object
        ur = np.rint(uv_right).astype(int)
        inside = (ur[:, 0] >= 0) & (ur[:, 0] < s.width) & (ur[:, 1] >= 0) & (ur[:, 1] < s.height) & same
        ids_right = frame.right_buffers.object_id[ur[inside, 1], ur[inside, 0]]
        assert (ids_right == left.object_id[inside]).mean() > 0.9


def test_textures_follow_the_surface_so_both_views_match() -> None:
    s = SynthSettings(noise_sigma=0.0, image_scale=0.5)
    scene = Scene.from_boxes([[-2.0, 1.65, 12.0], [3.0, 1.65, 20.0]], [[1.5, 1.6, 3.9], [1.5, 1.7, 4.2]],
                             [0.4, -1.0], seed=3)
    frame = render_scene(scene, s)
    lb, rb = frame.left_buffers, frame.right_buffers
    vs, us = np.nonzero(np.ones((s.height, s.width), bool))
    uv_r = _project(s.P3, lb.xyz_in_rect.reshape(-1, 3).astype(np.float64))
    ur = np.rint(uv_r).astype(int)
    ok = (ur[:, 0] >= 0) & (ur[:, 0] < s.width) & (ur[:, 1] >= 0) & (ur[:, 1] < s.height)
    vs, us, ur = vs[ok], us[ok], ur[ok]
    # pixels whose nearest right pixel sees the same point (within 1 cm) have the same colour
    near = np.linalg.norm(rb.xyz_in_rect[ur[:, 1], ur[:, 0]] - lb.xyz_in_rect[vs, us], axis=1) < 0.01
    near &= rb.object_id[ur[:, 1], ur[:, 0]] == lb.object_id[vs, us]
    assert near.sum() > 1000
    left_rgb = frame.left[vs[near], us[near]].astype(float)
    right_rgb = frame.right[ur[near, 1], ur[near, 0]].astype(float)
    matched = np.abs(left_rgb - right_rgb).mean()
    shuffled = np.abs(left_rgb - np.random.default_rng(0).permutation(right_rgb)).mean()
    assert matched < 4.0 and shuffled > 5 * matched


def test_matching_has_texture_everywhere_but_on_dark_car_parts() -> None:
    frame = render_frame(np.random.default_rng(5), SynthSettings(noise_sigma=0.0))
    gray = cv2.cvtColor(frame.left, cv2.COLOR_RGB2GRAY).astype(float)
    h, w = gray.shape

    def tiles(a):
        return a[: h // 15 * 15, : w // 18 * 18].reshape(h // 15, 15, w // 18, 18)

    std = tiles(gray).std(axis=(1, 3))
    car = tiles((frame.left_buffers.object_id >= 0).astype(float)).mean(axis=(1, 3))
    # the background is textured everywhere; car tiles mostly, but tyres, glass, trim and the dark
    # inside of the wheel arches are weakly textured on purpose (as on real cars)
    assert std[car == 0].min() > 1.5, std[car == 0].min()
    assert (car > 0).sum() > 20 and (std[car > 0] > 1.5).mean() > 0.8


def test_ground_at_camera_height_and_wall_far(frames) -> None:
    lb = frames[0].left_buffers
    ground = lb.object_id == GROUND_ID
    wall = lb.object_id == WALL_ID
    assert ground.mean() > 0.2 and wall.mean() > 0.2
    np.testing.assert_allclose(lb.xyz_in_rect[ground][:, 1], 1.65, atol=1e-4)
    np.testing.assert_allclose(lb.xyz_in_rect[wall][:, 2], 200.0, atol=1e-3)
    # the bottom row sees the ground where no object stands, the top row only the wall
    assert (ground[-1] | (lb.object_id[-1] >= 0)).all() and ground[-1].any() and wall[0].all()


def test_bad_scenes_are_refused() -> None:
    with pytest.raises(SynthError, match="in front"):
        render_scene(Scene.from_boxes([[0.0, 1.65, 0.5]], [[1.5, 1.6, 3.9]], [0.0]), HALF)
    with pytest.raises(SynthError, match="positive"):
        render_scene(Scene.from_boxes([[0.0, 1.65, 10.0]], [[1.5, 0.0, 3.9]], [0.0]), HALF)
    with pytest.raises(SynthError):
        Scene.from_boxes([[0.0, 1.65, 10.0]], [[1.5, 1.6, 3.9]], [0.0], types=["Truck"])
    empty = render_scene(Scene.from_boxes(np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0)), HALF)
    assert empty.labels == [] and (empty.left_buffers.object_id < 0).all()


def test_brightness_difference_reaches_the_right_image() -> None:
    s = SynthSettings(image_scale=0.5, noise_sigma=0.0)
    base = Scene.from_boxes([[0.0, 1.65, 12.0]], [[1.5, 1.6, 3.9]], [0.3], seed=1)
    plain = render_scene(base, s)
    brighter = render_scene(Scene(**{**base.__dict__, "right_gain": 1.06}), s)
    np.testing.assert_array_equal(plain.left, brighter.left)
    ratio = brighter.right.astype(float).mean() / plain.right.astype(float).mean()
    assert ratio == pytest.approx(1.06, abs=0.01)
