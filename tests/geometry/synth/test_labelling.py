"""The label_2 lines of a rendered frame: tight boxes, truncation, occlusion, DontCare, hidden objects."""

from __future__ import annotations

import numpy as np
import pytest

from geometry.boxes3d import alpha_from_ry, corners_from_boxes, wrap_angle
from geometry.synth.render import render_scene
from geometry.synth.scenes import Scene
from geometry.synth.settings import SynthSettings

HALF = SynthSettings(image_scale=0.5)


def _project(P: np.ndarray, xyz: np.ndarray) -> np.ndarray:
    uvw = xyz @ P[:, :3].T + P[:, 3]
    return uvw[..., :2] / uvw[..., 2:3]


def _labelled(frame):
    """(label, object index) for the Car/Van lines."""
    return [(lab, int(i)) for lab, i in zip(frame.labels, frame.label_object) if lab.type != "DontCare"]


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


def test_label_bbox_is_tight_box_of_visible_pixels(frames) -> None:
    for frame in frames:
        ids = frame.left_buffers.object_id
        for lab, i in zip(frame.labels, frame.label_object):
            vs, us = np.nonzero(ids == i)
            assert lab.bbox == (us.min(), vs.min(), us.max(), vs.max())
        unlabelled = set(range(frame.scene.num_objects)) - set(frame.label_object.tolist())
        assert not (set(np.unique(ids).tolist()) & unlabelled)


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
