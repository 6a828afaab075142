"""The dense alignment on the real KITTI frame, against boxes fitted to its LiDAR scan.

``tests/data/kitti_demo/label_2/srcnn_demo.txt`` holds the boxes that ``scripts/fit_lidar_boxes.py``
fits to the scan (tight boxes whose visible faces touch the nearest LiDAR points of each car; the
method is in that script's docstring). The oracle's measurements are derived from them as for the
synthetic sets; both alignments start 3 m off (either side) and are compared with the boxes' depth.
Four cars pass the oracle's filters: two within 20 m, two at 20-40 m.
"""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest

from geometry.pipeline.alignment import AlignmentOptions, align_boxes
from geometry.calib import read_calib
from geometry.kitti.dataset import read_rgb
from geometry.kitti.labels import read_labels
from geometry.eval.oracle import oracle_measurements
from tests.support import REPO



def _fitter():
    spec = importlib.util.spec_from_file_location("fit_lidar_boxes", REPO / "scripts" / "fit_lidar_boxes.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_committed_boxes_are_what_the_fitter_gives(kitti_demo, tmp_path) -> None:
    out = tmp_path / "fit.txt"
    fitter = _fitter()
    fitter.main(["--out", str(out)])
    assert read_labels(out) == read_labels(kitti_demo / "label_2" / "srcnn_demo.txt")


@pytest.fixture(scope="module")
def real_errors(kitti_demo):
    calib = read_calib(kitti_demo / "calib" / "srcnn_demo.txt")
    stereo = calib.stereo
    left = read_rgb(kitti_demo / "image_2" / "srcnn_demo.png")
    right = read_rgb(kitti_demo / "image_3" / "srcnn_demo.png")
    labels = read_labels(kitti_demo / "label_2" / "srcnn_demo.txt")
    dets, truth = oracle_measurements(labels, stereo, (left.shape[1], left.shape[0]), np.random.default_rng(0), 0.0)
    loc = truth["location"]
    errors = {}
    for surface in ("box", "front"):
        per_start = []
        for offset in (3.0, -3.0):
            res = align_boxes(left, right, stereo, loc, truth["dimensions"], truth["rotation_y"], dets.boxes_left,
                              dets.boundary_u, z_start_m=loc[:, 2] + offset, options=AlignmentOptions(surface=surface))
            assert res.aligned.all()
            per_start.append(res.depth_m - loc[:, 2])
        errors[surface] = np.array(per_start)
    return loc[:, 2], errors


def test_front_surface_meets_the_real_frame_targets(real_errors) -> None:
    z, errors = real_errors
    near, mid = z < 20, (z >= 20) & (z < 40)
    assert near.sum() == 2 and mid.sum() == 2
    summary = {s: (float(np.median(np.abs(e[:, near]))), float(np.median(np.abs(e[:, mid])))) for s, e in errors.items()}
    print("\nreal frame, median |dz| (0-20 m, 20-40 m):", {s: tuple(round(v, 3) for v in m) for s, m in summary.items()},
          "\nper car (z, box, front):", [(round(float(a), 1), round(float(b), 2), round(float(c), 2))
                                          for a, b, c in zip(z, errors["box"][0], errors["front"][0])])
    assert summary["front"][0] <= 0.20 and summary["front"][1] <= 0.60
    # the paper's alignment does less well on the near cars (measured: 0.205 m against 0.137 m)
    assert summary["box"][0] > summary["front"][0]
