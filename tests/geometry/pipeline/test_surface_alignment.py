"""The front-surface refinement (geometry/pipeline/surface_alignment.py, docs/GEOMETRY.md section 2a) on near
car bodies, and its quantile helper. The scenes are hand-placed (not frames of the seed its
parameters were chosen on): six cars at 7-19 m, oblique, rear and side views."""

from __future__ import annotations

import numpy as np
import pytest

from geometry.pipeline.alignment import AlignmentOptions, align_boxes
from geometry.eval.oracle import oracle_measurements
from geometry.pipeline.surface_alignment import FrontSurfaceOptions, low_quantile
from geometry.synth.render import render_scene
from geometry.synth.scenes import Scene
from geometry.synth.settings import SynthSettings

# two frames of three cars each, spread across the image so that each is mostly visible
SCENES = [
    (np.array([[-5.5, 1.65, 10.0], [0.5, 1.65, 16.0], [5.0, 1.65, 8.0]]),
     np.array([[1.5, 1.7, 4.2], [1.45, 1.6, 3.9], [1.55, 1.75, 4.4]]), np.array([0.3, -1.57, 2.2])),
    (np.array([[-4.0, 1.65, 13.0], [1.0, 1.65, 7.0], [6.5, 1.65, 19.0]]),
     np.array([[1.5, 1.6, 4.0], [1.45, 1.7, 4.1], [1.5, 1.65, 3.8]]), np.array([-1.2, 1.57, 0.8])),
]


@pytest.fixture(scope="module")
def near_errors():
    settings = SynthSettings()
    variants = {"box": AlignmentOptions(surface="box"), "front": AlignmentOptions(surface="front"),
                "front_recess": AlignmentOptions(surface="front", front=FrontSurfaceOptions(residual_recess_m=0.04))}
    errors = {name: [] for name in variants}
    for k, (loc, hwl, ry) in enumerate(SCENES):
        frame = render_scene(Scene.from_boxes(loc, hwl, ry, seed=20 + k), settings)
        size = (frame.left.shape[1], frame.left.shape[0])
        dets, truth = oracle_measurements(frame.labels, frame.stereo, size, np.random.default_rng(0), 0.0)
        t = truth["location"]
        for surface in errors:
            for offset in (2.93, -2.93):
                r = align_boxes(frame.left, frame.right, frame.stereo, t, truth["dimensions"], truth["rotation_y"],
                                dets.boxes_left, dets.boundary_u, z_start_m=t[:, 2] + offset,
                                options=variants[surface])
                assert r.aligned.all()
                errors[surface].append(r.depth_m - t[:, 2])
    return {s: np.concatenate(e) for s, e in errors.items()}


def test_front_surface_puts_near_cars_on_their_box_face(near_errors) -> None:
    box, front = near_errors["box"], near_errors["front"]
    print("\nbox:", box.round(3), "\nfront:", front.round(3))
    assert box.size >= 10  # both starts of at least five cars
    # the paper's SSD sits behind the car's front (the median recess)
    assert np.median(box) > 0.1
    # the refinement: the cars on or near the face (measured with the oracle's keypoints, which are
    # the network's training targets: median 0.094 m, 4 of 12 within 0.075 m, against 0.35 m for
    # the box surface)
    assert np.median(np.abs(front)) <= 0.10
    assert (np.abs(front) <= 0.075).sum() >= 4
    assert np.all(np.abs(front) <= np.abs(box) + 0.01)  # and none worse than the paper's


def test_residual_recess_removes_the_near_cars_deep_bias(near_errors) -> None:
    # the default takes no residual recess off, so the refined faces stay a few cm deep; the option
    # (4 cm up to 10 m, fading out at 20 m) brings them to the face
    plain, recessed = near_errors["front"], near_errors["front_recess"]
    print("\nwith recess:", recessed.round(3))
    # measured: plain median 0.094 m (none nearer than -0.03 m), with the recess 0.061 m
    assert np.all(plain > -0.03) and np.median(plain) > 0.03
    assert np.median(np.abs(recessed)) < 0.75 * np.median(np.abs(plain))
    assert (np.abs(recessed) < 0.03).sum() >= (np.abs(plain) < 0.03).sum()


def test_low_quantile_is_numpys_nanquantile_per_row() -> None:
    rng = np.random.default_rng(0)
    values = rng.normal(size=(50, 24))
    values[rng.random(values.shape) < 0.4] = np.nan
    values[3] = np.nan  # a row without values
    values[4, 1:] = np.nan  # a row with one
    q = rng.random(50)
    got = low_quantile(values, q)
    for i in range(50):
        if np.isnan(values[i]).all():
            assert np.isnan(got[i])
        else:
            assert got[i] == pytest.approx(np.nanquantile(values[i], q[i]), abs=1e-12)
