"""The synthetic stereo renderer: its geometry, its labels, its files.

The geometry checks use the renderer's per-pixel buffers (depth, object id, surface point) and
an independent ray caster (:func:`trace_rays`, every ray against every box, no culling).
"""

from __future__ import annotations

import hashlib
from pathlib import Path

import cv2
import numpy as np
import pytest

from geometry.boxes3d import alpha_from_ry, corners_from_boxes, wrap_angle
from geometry.calib import KITTI_P2, KITTI_P3
from geometry.kitti.dataset import KittiFolder
from geometry.kitti.labels import read_labels
from geometry.synth.scenes import (GROUND_ID, WALL_ID, Scene, SynthError, SynthSettings, backproject,
                              generate_dataset, render_frame, render_scene, sample_scene, split_ids,
                              trace_rays)

HALF = SynthSettings(image_scale=0.5)


@pytest.fixture(scope="module")
def frames() -> list:
    """Full-resolution frames with many objects (occlusions, truncations)."""
    settings = SynthSettings()
    out = []
    seed = 0
    while len(out) < 3:
        frame = render_frame(np.random.default_rng([123, seed]), settings)
        seed += 1
        if frame.scene.num_objects >= 5:
            out.append(frame)
    return out


def _project(P: np.ndarray, xyz: np.ndarray) -> np.ndarray:
    uvw = xyz @ P[:, :3].T + P[:, 3]
    return uvw[..., :2] / uvw[..., 2:3]


def _labelled(frame):
    """(label, object index) for the Car/Van lines."""
    return [(lab, int(i)) for lab, i in zip(frame.labels, frame.label_object) if lab.type != "DontCare"]


# --- cameras ---------------------------------------------------------------------------------
def test_cameras_are_kittis() -> None:
    s = SynthSettings()
    assert (s.width, s.height) == (1242, 375)
    np.testing.assert_array_equal(s.P2, KITTI_P2)
    np.testing.assert_array_equal(s.P3, KITTI_P3)
    st = s.stereo
    assert st.fx == pytest.approx(721.5377) and st.cx == pytest.approx(609.5593)
    assert st.cy == pytest.approx(172.854) and st.baseline_m == pytest.approx(0.5327, abs=1e-4)
    # half scale keeps the field of view: same baseline, halved focal length and principal point
    assert (HALF.width, HALF.height) == (621, 188)
    assert HALF.stereo.fx == pytest.approx(721.5377 / 2) and HALF.stereo.baseline_m == pytest.approx(st.baseline_m)


# --- geometry of the rendered pair ---------------------------------------------------------
def test_projected_3d_box_contains_label_bbox(frames) -> None:
    checked = tight = 0
    for frame in frames:
        P2 = frame.calib.P2
        w, h = frame.left.shape[1], frame.left.shape[0]
        for lab, _ in _labelled(frame):
            corners = corners_from_boxes(np.array([lab.location]), np.array([lab.dimensions]),
                                         np.array([lab.rotation_y]))[0]
            uv = _project(P2, corners)
            x1, y1, x2, y2 = lab.bbox
            lo, hi = uv.min(axis=0), uv.max(axis=0)
            assert lo[0] - 1e-6 <= x1 <= x2 <= hi[0] + 1e-6, (lab, lo, hi)
            assert lo[1] - 1e-6 <= y1 <= y2 <= hi[1] + 1e-6, (lab, lo, hi)
            checked += 1
            if lab.occluded == 0 and lab.truncated == 0 and lo[0] > 0 and hi[0] < w - 1 and hi[1] < h - 1:
                # the rounded body fills most of its box's projection (its corners are cut off, so
                # the silhouette is narrower than the projected box, never wider)
                fill_u, fill_v = (x2 - x1) / (hi[0] - lo[0]), (y2 - y1) / (hi[1] - lo[1])
                assert fill_u > 0.75 and fill_v > 0.8, (lab, fill_u, fill_v)
                tight += 1
    assert checked >= 10 and tight >= 3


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


def test_label_bbox_is_tight_box_of_visible_pixels(frames) -> None:
    for frame in frames:
        ids = frame.left_buffers.object_id
        for lab, i in zip(frame.labels, frame.label_object):
            vs, us = np.nonzero(ids == i)
            assert lab.bbox == (us.min(), vs.min(), us.max(), vs.max())
        unlabelled = set(range(frame.scene.num_objects)) - set(frame.label_object.tolist())
        assert not (set(np.unique(ids).tolist()) & unlabelled)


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


# --- labels ----------------------------------------------------------------------------------
def test_labels_are_consistent(frames) -> None:
    for frame in frames:
        for lab, i in _labelled(frame):
            x, y, z = lab.location
            assert y == pytest.approx(1.65)
            assert abs(wrap_angle(lab.alpha - alpha_from_ry(lab.rotation_y, x, z))) <= 0.006
            assert -np.pi <= lab.rotation_y <= np.pi
            assert 0.0 <= lab.truncated <= 1.0 and lab.occluded in (0, 1, 2)
            assert lab.location == tuple(frame.scene.location[i])
            assert lab.type == frame.scene.types[i]


def test_truncation_of_objects_cut_by_the_border(frames) -> None:
    cut = whole = 0
    for frame in frames:
        w, h = frame.left.shape[1], frame.left.shape[0]
        for lab, _ in _labelled(frame):
            corners = corners_from_boxes(np.array([lab.location]), np.array([lab.dimensions]),
                                         np.array([lab.rotation_y]))[0]
            uv = _project(frame.calib.P2, corners)
            x1, y1, x2, y2 = lab.bbox
            if x1 == 0 or x2 == w - 1 or y2 == h - 1:
                assert lab.truncated > 0, lab
                cut += 1
            if uv.min() >= 0 and uv[:, 0].max() <= w - 1 and uv[:, 1].max() <= h - 1:
                assert lab.truncated == 0, lab
                whole += 1
    assert cut >= 1 and whole >= 3


def test_truncation_and_occlusion_of_a_hand_made_scene() -> None:
    s = HALF
    scene = Scene.from_boxes(
        location=[[0.0, 1.65, 10.0], [0.3, 1.65, 17.0], [-9.0, 1.65, 9.0], [6.0, 1.65, 30.0], [2.0, 1.65, 58.0]],
        dimensions=[[1.5, 1.6, 3.9]] * 5, rotation_y=[0.0, 0.2, 1.4, -0.5, 0.0])
    frame = render_scene(scene, s)
    by_obj = dict(zip(frame.label_object.tolist(), frame.labels))
    front, behind, cut, free, far = (by_obj[i] for i in range(5))
    assert front.occluded == 0 and front.truncated == 0
    assert behind.occluded >= 1 and frame.visible_fraction[1] < 0.95
    assert cut.truncated > 0.1 and cut.bbox[0] == 0
    assert free.occluded == 0 and free.truncated == 0
    # 1.5 m at 58 m is ~19 px at full resolution: below the 25 px limit
    assert far.type == "DontCare" and far.location == (-1000.0, -1000.0, -1000.0)


def test_fully_hidden_objects_get_no_line() -> None:
    scene = Scene.from_boxes([[0.0, 1.65, 8.0], [0.0, 1.65, 20.0]], [[2.5, 2.0, 5.0], [1.2, 1.5, 3.5]], [0.0, 0.0])
    frame = render_scene(scene, HALF)
    assert frame.label_object.tolist() == [0]
    assert frame.visible_fraction[1] == 0.0


def test_bad_scenes_are_refused() -> None:
    with pytest.raises(SynthError, match="in front"):
        render_scene(Scene.from_boxes([[0.0, 1.65, 0.5]], [[1.5, 1.6, 3.9]], [0.0]), HALF)
    with pytest.raises(SynthError, match="positive"):
        render_scene(Scene.from_boxes([[0.0, 1.65, 10.0]], [[1.5, 0.0, 3.9]], [0.0]), HALF)
    with pytest.raises(SynthError):
        Scene.from_boxes([[0.0, 1.65, 10.0]], [[1.5, 1.6, 3.9]], [0.0], types=["Truck"])
    empty = render_scene(Scene.from_boxes(np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0)), HALF)
    assert empty.labels == [] and (empty.left_buffers.object_id < 0).all()


def test_scenes_follow_the_spec() -> None:
    rng = np.random.default_rng(0)
    s = SynthSettings()
    scenes = [sample_scene(rng, s) for _ in range(300)]
    counts = np.array([sc.num_objects for sc in scenes])
    assert counts.min() == 0 and counts.max() == 10
    types = np.concatenate([sc.types for sc in scenes])
    dims = np.concatenate([sc.dimensions for sc in scenes])
    loc = np.concatenate([sc.location for sc in scenes])
    cars = dims[types == "Car"]
    assert len(cars) > 1000 and 0.05 < (types == "Van").mean() < 0.25
    np.testing.assert_allclose(cars.mean(0), [1.53, 1.63, 3.88], atol=0.04)
    np.testing.assert_allclose(cars.std(0), [0.14, 0.10, 0.43], rtol=0.2)
    assert dims[types == "Van"].mean(0)[2] > cars.mean(0)[2] + 0.8
    assert np.abs(loc[:, 0]).max() <= 20 and loc[:, 2].min() >= 4 and loc[:, 2].max() <= 60
    ry = np.concatenate([sc.rotation_y for sc in scenes])
    assert ry.min() < -3.0 and ry.max() > 3.0
    gains = np.array([sc.right_gain for sc in scenes])
    assert 0.15 < (gains != 1.0).mean() < 0.45 and np.abs(gains - 1).max() <= 0.08
    # never interpenetrating: the rotated BEV footprints of any two objects do not intersect
    for sc in scenes[:120]:
        for i in range(sc.num_objects):
            for j in range(i):
                a = ((sc.location[i, 0], sc.location[i, 2]), (sc.dimensions[i, 2], sc.dimensions[i, 1]),
                     -np.degrees(sc.rotation_y[i]))
                b = ((sc.location[j, 0], sc.location[j, 2]), (sc.dimensions[j, 2], sc.dimensions[j, 1]),
                     -np.degrees(sc.rotation_y[j]))
                assert cv2.rotatedRectangleIntersection(a, b)[0] == cv2.INTERSECT_NONE


def test_brightness_difference_reaches_the_right_image() -> None:
    s = SynthSettings(image_scale=0.5, noise_sigma=0.0)
    base = Scene.from_boxes([[0.0, 1.65, 12.0]], [[1.5, 1.6, 3.9]], [0.3], seed=1)
    plain = render_scene(base, s)
    brighter = render_scene(Scene(**{**base.__dict__, "right_gain": 1.06}), s)
    np.testing.assert_array_equal(plain.left, brighter.left)
    ratio = brighter.right.astype(float).mean() / plain.right.astype(float).mean()
    assert ratio == pytest.approx(1.06, abs=0.01)


# --- the dataset on disk ---------------------------------------------------------------------
def _digest(root: Path) -> dict[str, str]:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


def test_generate_dataset_layout_and_round_trip(tmp_path: Path) -> None:
    record = generate_dataset(tmp_path / "d", 6, seed=3, val_fraction=0.5, progress=False, settings=HALF)
    kf = KittiFolder(tmp_path / "d")
    train, val = kf.split_ids("train"), kf.split_ids("val")
    assert sorted(train + val) == [f"{i:06d}" for i in range(6)] and len(val) == 3
    assert record["seed"] == 3 and record["settings"]["image_scale"] == 0.5 and record["complete"]
    assert record["stats"]["Car"] == sum(lab.type == "Car" for i in range(6) for lab in kf.labels(f"{i:06d}"))
    for i in range(6):
        fid = f"{i:06d}"
        frame = render_frame(np.random.default_rng([3, i]), HALF)
        assert kf.labels(fid) == frame.labels
        np.testing.assert_array_equal(kf.read_left(fid), frame.left)
        np.testing.assert_array_equal(kf.read_right(fid), frame.right)
        calib = kf.calib(fid)
        np.testing.assert_allclose(calib.P2, HALF.P2, rtol=1e-12)
        np.testing.assert_array_equal(calib.R0_rect, np.eye(3))
        assert calib.Tr_velo_to_cam is not None and calib.stereo.baseline_m == pytest.approx(0.5327, abs=1e-4)
    assert (tmp_path / "d" / "synth.json").is_file()


def test_same_seed_gives_identical_bytes(tmp_path: Path) -> None:
    s = SynthSettings(image_scale=0.25)
    generate_dataset(tmp_path / "a", 4, seed=11, progress=False, settings=s)
    generate_dataset(tmp_path / "b", 4, seed=11, progress=False, settings=s)
    generate_dataset(tmp_path / "c", 4, seed=12, progress=False, settings=s)
    a, b, c = _digest(tmp_path / "a"), _digest(tmp_path / "b"), _digest(tmp_path / "c")
    assert len(a) == 4 * 4 + 3 and a == b
    assert a["training/image_2/000000.png"] != c["training/image_2/000000.png"]
    # a frame does not depend on how many frames are drawn
    generate_dataset(tmp_path / "e", 2, seed=11, progress=False, settings=s)
    e = _digest(tmp_path / "e")
    assert e["training/image_3/000001.png"] == a["training/image_3/000001.png"]


def test_worker_processes_write_the_same_bytes(tmp_path: Path) -> None:
    """Frame i is drawn from (seed, i) alone, so frames rendered by worker processes are the
    single-process files byte for byte, record included."""
    s = SynthSettings(image_scale=0.25)
    one = generate_dataset(tmp_path / "one", 5, seed=4, progress=False, settings=s)
    two = generate_dataset(tmp_path / "two", 5, seed=4, progress=False, settings=s, workers=2)
    a, b = _digest(tmp_path / "one"), _digest(tmp_path / "two")
    assert len(a) == 5 * 4 + 3 and a == b  # synth.json too: how it was rendered is not part of the data
    assert one == two
    with pytest.raises(SynthError, match="workers"):
        generate_dataset(tmp_path / "x", 2, progress=False, settings=s, workers=0)


def test_generate_dataset_refuses_bad_input(tmp_path: Path) -> None:
    with pytest.raises(SynthError, match="count"):
        generate_dataset(tmp_path / "x", 0, progress=False)
    with pytest.raises(SynthError, match="val_fraction"):
        generate_dataset(tmp_path / "x", 2, val_fraction=1.5, progress=False)
    other = tmp_path / "other"
    other.mkdir()
    (other / "notes.txt").write_text("keep me")
    with pytest.raises(SynthError, match="not empty"):
        generate_dataset(other, 1, progress=False, settings=HALF, overwrite=True)
    assert (other / "notes.txt").read_text() == "keep me"
    s = SynthSettings(image_scale=0.2)
    generate_dataset(tmp_path / "d", 3, progress=False, settings=s)
    with pytest.raises(SynthError, match="not empty"):
        generate_dataset(tmp_path / "d", 2, progress=False, settings=s)
    generate_dataset(tmp_path / "d", 2, progress=False, settings=s, overwrite=True)
    assert sorted(p.name for p in (tmp_path / "d" / "training" / "image_2").iterdir()) == ["000000.png", "000001.png"]
    with pytest.raises(SynthError):
        SynthSettings(image_scale=0.0)


def test_split_ids() -> None:
    train, val = split_ids(10, 0, 0.3)
    assert len(val) == 3 and not set(train) & set(val) and len(train) + len(val) == 10
    assert split_ids(2, 0, 0.01)[1] and split_ids(2, 0, 0.99)[0]
    assert split_ids(5, 0, 0.0)[1] == [] and split_ids(5, 0, 1.0)[0] == []
    assert split_ids(10, 0, 0.3) == split_ids(10, 0, 0.3) != split_ids(10, 1, 0.3)


def test_written_labels_read_back(tmp_path: Path) -> None:
    generate_dataset(tmp_path / "d", 2, seed=1, progress=False, settings=HALF)
    text = (tmp_path / "d" / "training" / "label_2" / "000000.txt").read_text()
    for line in text.splitlines():
        fields = line.split()
        assert len(fields) == 15
        if fields[0] == "DontCare":
            assert fields[1:4] == ["-1", "-1", "-10"] and fields[-4:] == ["-1000", "-1000", "-1000", "-10"]
    assert read_labels(tmp_path / "d" / "training" / "label_2" / "000000.txt") == \
        render_frame(np.random.default_rng([1, 0]), HALF).labels
