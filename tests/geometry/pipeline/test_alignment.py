"""Dense alignment: sampling, the valid region, ray-box depths, and depth recovery on rendered scenes."""

from __future__ import annotations

import numpy as np
import pytest

from geometry.pipeline.alignment import (ALIGN_OK, ALIGN_TOO_FEW_PIXELS, AlignmentOptions, align_boxes, bilinear_sample,
                                ray_box_depth, row_image, valid_region_pixels)
from geometry.boxes3d import corners_from_boxes
from geometry.errors import ShapeError
from geometry.synth.render import render_scene
from geometry.synth.scenes import Scene
from geometry.synth.settings import SynthSettings

LOC = np.array([[-4.0, 1.65, 8.0], [3.0, 1.65, 15.0], [-2.5, 1.65, 25.0], [-9.0, 1.65, 33.0]])
HWL = np.array([[1.5, 1.7, 4.2], [1.45, 1.6, 3.9], [1.55, 1.75, 4.4], [1.5, 1.6, 4.0]])
RY = np.array([0.4, -1.2, 2.5, 0.9])


@pytest.fixture(scope="module")
def scene_frame():
    settings = SynthSettings(body="box")  # box bodies: the exact model of the alignment
    frame = render_scene(Scene.from_boxes(LOC, HWL, RY, seed=3), settings)
    return frame, settings


def boxes_of(stereo, loc, hwl, ry):
    uv = stereo.project_left(corners_from_boxes(loc, hwl, ry))
    return np.concatenate([uv.min(1), uv.max(1)], 1)


def naive_bilinear(img: np.ndarray, u: float, v: float) -> np.ndarray:
    f = img.astype(np.float64)
    h, w = f.shape[:2]
    x0, y0 = min(int(np.floor(u)), w - 2), min(int(np.floor(v)), h - 2)
    ax, ay = u - x0, v - y0
    top = f[y0, x0] * (1 - ax) + f[y0, x0 + 1] * ax
    bottom = f[y0 + 1, x0] * (1 - ax) + f[y0 + 1, x0 + 1] * ax
    return top * (1 - ay) + bottom * ay


def test_bilinear_sample_matches_the_formula() -> None:
    rng = np.random.default_rng(0)
    img = rng.integers(0, 256, (40, 60, 3), dtype=np.uint8)
    u = np.concatenate([rng.uniform(0, 59, 200), [0.0, 59.0, 12.5]])
    v = np.concatenate([rng.uniform(0, 39, 200), [0.0, 39.0, 7.25]])
    vals, inside = bilinear_sample(row_image(img), u, v)
    ref = np.array([naive_bilinear(img, a, b) for a, b in zip(u, v)])
    np.testing.assert_allclose(vals, ref, atol=1e-3)
    assert inside.all()
    # a row crop samples the same values at full-image coordinates
    crop = row_image(img, (5, 20))
    vals_c, inside_c = bilinear_sample(crop, u, v)
    in_rows = (v >= 5) & (v <= 19)
    np.testing.assert_array_equal(inside_c, in_rows)
    np.testing.assert_allclose(vals_c[in_rows], ref[in_rows], atol=1e-3)
    _, outside = bilinear_sample(row_image(img), np.array([-0.5, 59.5, 3.0]), np.array([3.0, 3.0, 39.5]))
    assert not outside.any()


def test_valid_region_is_between_boundaries_in_the_lower_half() -> None:
    boxes = np.array([[100.0, 50.0, 300.0, 150.0], [10.0, 10.0, 20.0, 30.0]])
    bnd = np.array([[150.0, 260.0], [np.nan, np.nan]])
    uv, mask = valid_region_pixels(boxes, bnd, (400, 200), max_pixels=500)
    assert uv.shape == (2, 500, 2) and mask.shape == (2, 500)
    a = uv[0][mask[0]]
    assert a[:, 0].min() >= 150 and a[:, 0].max() <= 260
    assert a[:, 1].min() >= 100 and a[:, 1].max() <= 150
    assert mask[0].sum() > 300  # a grid over the whole region, not a corner of it
    b = uv[1][mask[1]]
    assert len(b) == 11 * 11 and b[:, 1].min() == 20 and b[:, 0].min() == 10
    np.testing.assert_array_equal(a, np.round(a))


def test_ray_box_depth_matches_the_renderer(scene_frame) -> None:
    frame, settings = scene_frame
    stereo = settings.stereo
    boxes = boxes_of(stereo, LOC, HWL, RY)
    uv, mask = valid_region_pixels(boxes, boxes[:, [0, 2]], (settings.width, settings.height), 400)
    depth, hit = ray_box_depth(uv, mask, stereo, LOC, HWL, RY)
    assert hit.sum(1).min() > 50
    u, v = uv[..., 0].astype(int), uv[..., 1].astype(int)
    buf_z = frame.left_buffers.xyz_in_rect[v, u, 2]
    own = frame.left_buffers.object_id[v, u] == np.arange(len(LOC))[:, None]
    sel = hit & own
    assert sel.sum() > 0.8 * hit.sum()  # the bottom-half region is the object's own surface
    np.testing.assert_allclose(depth[sel], buf_z[sel], atol=2e-3)
    # the pixel filters only remove pixels
    _, hit_f = ray_box_depth(uv, mask, stereo, LOC, HWL, RY, edge_margin_px=1.5, min_incidence_cos=0.2)
    assert np.all(hit_f <= hit) and hit_f.sum() < hit.sum()


@pytest.mark.parametrize("offset_m", [3.07, -3.07])
def test_alignment_recovers_depth_from_3m_off(scene_frame, offset_m: float) -> None:
    frame, settings = scene_frame
    stereo = settings.stereo
    boxes = boxes_of(stereo, LOC, HWL, RY)
    start = LOC[:, 2] + offset_m
    res = align_boxes(frame.left, frame.right, stereo, LOC, HWL, RY, boxes, boxes[:, [0, 2]], z_start_m=start)
    assert np.all(res.status == ALIGN_OK) and res.aligned.all()
    err = np.abs(res.depth_m - LOC[:, 2])
    assert err[:2].max() < 0.05, err   # 8 m and 15 m
    assert err[2:].max() < 0.4, err    # 25 m and 33 m: 0.4 m is 0.14 px of disparity at 33 m
    assert np.all(res.n_pixels >= 100)


def test_subpixel_step_is_not_quantised(scene_frame) -> None:
    frame, settings = scene_frame
    stereo = settings.stereo
    boxes = boxes_of(stereo, LOC, HWL, RY)
    start = LOC[:, 2] + 3.07
    kw = dict(z_start_m=start)
    # the SSD search alone (the front-surface step would move the result off the grid anyway)
    para = align_boxes(frame.left, frame.right, stereo, LOC, HWL, RY, boxes, boxes[:, [0, 2]],
                       options=AlignmentOptions(surface="box"), **kw)
    grid = align_boxes(frame.left, frame.right, stereo, LOC, HWL, RY, boxes, boxes[:, [0, 2]],
                       options=AlignmentOptions(subpixel="none", surface="box"), **kw)
    steps = (grid.depth_m - start) / 0.05
    np.testing.assert_allclose(steps, np.round(steps), atol=1e-6)  # on the 5 cm grid
    off_grid = np.abs((para.depth_m - start) / 0.05 - np.round((para.depth_m - start) / 0.05))
    assert np.all(off_grid > 1e-3)
    assert np.mean(np.abs(para.depth_m - LOC[:, 2])) < np.mean(np.abs(grid.depth_m - LOC[:, 2]))


def test_too_few_pixels_keeps_the_start_depth(scene_frame) -> None:
    frame, settings = scene_frame
    stereo = settings.stereo
    boxes = boxes_of(stereo, LOC, HWL, RY)
    bnd = boxes[:, [0, 2]].copy()
    col = np.floor(boxes[1, 0]) + 10
    bnd[1] = [col + 0.1, col + 0.9]  # no whole pixel column inside
    start = LOC[:, 2] + 1.0
    res = align_boxes(frame.left, frame.right, stereo, LOC, HWL, RY, boxes, bnd, z_start_m=start)
    assert res.status[1] == ALIGN_TOO_FEW_PIXELS and not res.aligned[1]
    assert res.depth_m[1] == start[1]
    assert res.aligned[[0, 2, 3]].all()


def test_bad_images_raise(scene_frame) -> None:
    frame, settings = scene_frame
    boxes = boxes_of(settings.stereo, LOC, HWL, RY)
    with pytest.raises(ShapeError):
        align_boxes(frame.left, frame.right[:-1], settings.stereo, LOC, HWL, RY, boxes, boxes[:, [0, 2]])
    with pytest.raises(ShapeError):
        align_boxes(frame.left[..., 0], frame.right, settings.stereo, LOC, HWL, RY, boxes, boxes[:, [0, 2]])


@pytest.fixture(scope="module")
def car_frame():
    """The same four objects as car bodies (rounded, recessed, wheels, specular paint)."""
    settings = SynthSettings()
    return render_scene(Scene.from_boxes(LOC, HWL, RY, seed=3), settings), settings


def test_car_bodies_bias_the_paper_alignment_deep_and_the_front_surface_fixes_it(car_frame) -> None:
    frame, settings = car_frame
    stereo = settings.stereo
    boxes = boxes_of(stereo, LOC, HWL, RY)
    errs = {}
    for surface in ("box", "front"):
        res = []
        for offset in (3.07, -3.07):
            r = align_boxes(frame.left, frame.right, stereo, LOC, HWL, RY, boxes, boxes[:, [0, 2]],
                            z_start_m=LOC[:, 2] + offset, options=AlignmentOptions(surface=surface))
            assert r.aligned.all()
            res.append(r.depth_m - LOC[:, 2])
        errs[surface] = np.array(res)
    print("\nbox:", errs["box"].round(3), "\nfront:", errs["front"].round(3))
    # the paper's model: the box face sits at a typical pixel's depth, behind the car's front
    assert np.all(errs["box"][:, :2] > 0.04), errs["box"]
    # the front surface: each near car's error shrinks, together by at least 30 %; none worse than 0.4 m
    near_front, near_box = np.abs(errs["front"][:, :2]), errs["box"][:, :2]
    assert np.all(near_front < near_box) and near_front.sum() < 0.7 * near_box.sum(), errs
    assert np.abs(errs["front"]).max() < 0.4


def test_front_surface_on_exact_boxes_finds_the_face_and_leaves_what_it_cannot_refine(scene_frame) -> None:
    from geometry.pipeline.surface_alignment import FrontSurfaceOptions, front_surface_depth

    frame, settings = scene_frame
    stereo = settings.stereo
    boxes = boxes_of(stereo, LOC, HWL, RY)
    uv, mask = valid_region_pixels(boxes, boxes[:, [0, 2]], (settings.width, settings.height), 600)
    depth, hit = ray_box_depth(uv, mask, stereo, LOC, HWL, RY, 1.5, 0.2)
    dz = np.where(hit, depth - LOC[:, 2:3], 0.0)
    z0 = LOC[:, 2] + np.array([0.3, -0.3, 0.3, -0.3])
    exact = FrontSurfaceOptions(residual_recess_m=0.0)
    res = front_surface_depth(frame.left, frame.right, uv, dz, hit, z0, stereo, exact)
    # on a box every pixel is on the face: the refinement goes back to it from 0.3 m off
    assert res.refined[:2].all() and np.abs(res.depth_m[:2] - LOC[:2, 2]).max() < 0.05, res.depth_m - LOC[:, 2]
    # the default takes no residual recess off; one that is set comes off, fading out with depth
    assert FrontSurfaceOptions().residual_recess_m == 0.0
    recessed = FrontSurfaceOptions(residual_recess_m=0.04)
    res_car = front_surface_depth(frame.left, frame.right, uv, dz, hit, z0, stereo, recessed)
    (r_a, r_b), r_m = recessed.residual_recess_ramp_m, recessed.residual_recess_m
    recess = r_m * np.clip((r_b - z0) / (r_b - r_a), 0.0, 1.0)
    assert recess[0] > 0.03 and np.allclose(res_car.depth_m, np.where(res.refined, res.depth_m - recess, z0))
    none = front_surface_depth(frame.left, frame.right, uv, dz, np.zeros_like(hit), z0, stereo)
    assert not none.refined.any() and np.array_equal(none.depth_m, z0)
