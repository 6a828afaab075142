"""The synthetic world's settings and scene sampling: KITTI's cameras, KITTI-like object statistics."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from geometry.calib import KITTI_P2, KITTI_P3
from geometry.synth.scenes import sample_scene
from geometry.synth.settings import SynthSettings

HALF = SynthSettings(image_scale=0.5)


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
