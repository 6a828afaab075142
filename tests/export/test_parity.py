"""export.parity.compare_detections on hand-made detection sets: what counts as identical."""

from __future__ import annotations

import numpy as np

from export.parity import BOX_TOL_PX, compare_detections
from geometry.detections import Detections


def _dets(n: int = 3) -> Detections:
    rng = np.random.default_rng(0)
    xy = rng.uniform(0, 300, (n, 2))
    left = np.concatenate([xy, xy + 40], axis=1)
    return Detections(scores=np.linspace(0.9, 0.5, n), labels=np.ones(n), boxes_left=left,
                      boxes_right=left - [10, 0, 10, 0], dimensions=np.tile([1.5, 1.6, 3.9], (n, 1)),
                      alpha=np.linspace(-3.1, 3.1, n), keypoint_u=left[:, 0] + 5,
                      keypoint_corner=np.arange(n) % 4, boundary_u=left[:, [0, 2]])


def _with(d: Detections, **changes) -> Detections:
    fields = {k: getattr(d, k).copy() for k in ("scores", "labels", "boxes_left", "boxes_right", "dimensions",
                                                 "alpha", "keypoint_u", "keypoint_corner", "boundary_u")}
    fields.update(changes)
    return Detections(**fields)


def test_identical_and_reordered_sets_agree() -> None:
    d = _dets()
    assert compare_detections("a", d, d, 96, 128).ok
    assert compare_detections("a", d, d[np.array([2, 0, 1])], 96, 128).ok
    assert compare_detections("empty", Detections.empty(), Detections.empty(), 96, 128).ok


def test_alpha_wraps_around() -> None:
    d = _dets()
    alpha = d.alpha.copy()
    alpha[0] += 2 * np.pi
    assert compare_detections("a", d, _with(d, alpha=alpha), 96, 128).ok


def test_each_kind_of_difference_is_caught() -> None:
    d = _dets()
    shifted = d.boxes_right.copy()
    shifted[1, 2] += 2 * BOX_TOL_PX
    cases = {
        "count": d[:2],
        "box": _with(d, boxes_right=shifted),
        "score": _with(d, scores=d.scores + 2e-4),
        "label": _with(d, labels=np.array([1, 2, 1])),
        "corner": _with(d, keypoint_corner=(d.keypoint_corner + 1) % 4),
        "keypoint": _with(d, keypoint_u=d.keypoint_u + 0.5),
        "boundary": _with(d, boundary_u=d.boundary_u - 0.5),
        "dimensions": _with(d, dimensions=d.dimensions * 1.01),
        "alpha": _with(d, alpha=d.alpha + 0.01),
    }
    for name, other in cases.items():
        result = compare_detections(name, d, other, 96, 128)
        assert not result.ok, name
        assert result.problems, name
