"""The alignment's photometric machinery on the real KITTI frame, checked against its LiDAR scan.

Patches: the six cars visible in the left image were boxed by hand after looking at it (pixel
boxes below). LiDAR points (velo -> rect with R0_rect and Tr_velo_to_cam) that project into a box,
lie more than 0.3 m above the road (rect y < 1.35 m; the camera is 1.65 m up) and within 5 m behind
the box's nearest points (5th percentile of depth) belong to that car. Around each such point an
11 x 11 patch takes its per-pixel depth offsets from a plane fitted to 1/depth of the car's LiDAR
points inside the patch (a constant depth when fewer than 4). Only points at >= 10 m are used:
nearer, on the car at 3-5 m to the right, LiDAR and image disagree by 3-6 px of disparity (the scan
is taken over 0.1 s while the car moves), which an independent 5 x 5 block matcher confirms, so the
LiDAR is no reference there (see docs/GEOMETRY.md).

Then :func:`geometry.pipeline.alignment.search_depth` (50 depths at 0.5 m, 20 at 0.05 m, parabola: the code
the alignment uses, with its bilinear sampling and SSD) runs from the LiDAR depth + 2 m, and the
disparity of its result is compared with the LiDAR's.
"""

from __future__ import annotations

import numpy as np
import pytest

from geometry.pipeline.alignment import AlignmentOptions, row_image, search_depth
from geometry.calib import read_calib
from geometry.kitti.dataset import read_rgb
from geometry.pipeline.cameras import camera_offsets

CAR_BOXES_PX = {"dark car, left kerb": (470, 180, 542, 235), "red car": (686, 180, 770, 255),
                "grey car, right": (735, 185, 905, 310), "blue SUV, right edge": (825, 190, 1242, 375),
                "teal car, far": (650, 178, 680, 212), "dark car, far right": (670, 178, 715, 225)}
PATCH = 11
MIN_DEPTH_M = 10.0


def lidar_patches(kitti_demo):
    calib = read_calib(kitti_demo / "calib" / "srcnn_demo.txt")
    stereo = calib.stereo
    left = read_rgb(kitti_demo / "image_2" / "srcnn_demo.png")
    right = read_rgb(kitti_demo / "image_3" / "srcnn_demo.png")
    velo = np.fromfile(kitti_demo / "velodyne" / "srcnn_demo.bin", dtype=np.float32).reshape(-1, 4)[:, :3]
    rect_from_velo = calib.rect_from_velo()
    xyz = velo.astype(np.float64) @ rect_from_velo[:3, :3].T + rect_from_velo[:3, 3]
    xyz = xyz[xyz[:, 2] > 2.0]
    uv = stereo.project_left(xyz)
    h, w = left.shape[:2]
    half = PATCH // 2
    inside = (uv[:, 0] >= half) & (uv[:, 0] < w - 1 - half) & (uv[:, 1] >= half) & (uv[:, 1] < h - 1 - half)
    xyz, uv = xyz[inside], uv[inside]
    gu, gv = (g.ravel() for g in np.meshgrid(np.arange(-half, half + 1), np.arange(-half, half + 1)))
    patches_uv, patches_dz, depth, car = [], [], [], []
    for name, (x1, y1, x2, y2) in CAR_BOXES_PX.items():
        on = (uv[:, 0] >= x1) & (uv[:, 0] <= x2) & (uv[:, 1] >= y1) & (uv[:, 1] <= y2) & (xyz[:, 1] < 1.35)
        if on.sum() < 5:
            continue
        z_near = np.percentile(xyz[on, 2], 5)
        on &= (xyz[:, 2] >= z_near - 0.5) & (xyz[:, 2] <= z_near + 5.0) & (xyz[:, 2] >= MIN_DEPTH_M)
        pu, pz = uv[on], xyz[on, 2]
        for i in range(len(pz)):  # one patch per LiDAR point: building the test set
            u0, v0 = np.round(pu[i]).astype(int)
            near = (np.abs(pu[:, 0] - u0) <= half) & (np.abs(pu[:, 1] - v0) <= half)
            z0, dz = pz[i], np.zeros(PATCH * PATCH)
            if near.sum() >= 4:
                a = np.c_[np.ones(near.sum()), pu[near, 0] - u0, pu[near, 1] - v0]
                coef = np.linalg.lstsq(a, 1.0 / pz[near], rcond=None)[0]
                inv = coef[0] + coef[1] * gu + coef[2] * gv
                if np.sqrt(np.mean((1.0 / (a @ coef) - pz[near]) ** 2)) > 0.15 or np.any(inv <= 0):
                    continue  # the points straddle two surfaces
                z0, dz = 1.0 / coef[0], 1.0 / inv - 1.0 / coef[0]
            patches_uv.append(np.c_[u0 + gu, v0 + gv])
            patches_dz.append(dz)
            depth.append(z0)
            car.append(name)
    return stereo, left, right, np.array(patches_uv, float), np.array(patches_dz), np.array(depth), np.array(car)


def centre_disparity_px(stereo, uv_centre: np.ndarray, depth_m: np.ndarray) -> np.ndarray:
    left, right = camera_offsets(stereo)
    x = (uv_centre[:, 0] - left.cx) / left.fx * (depth_m + left.offset[2]) - left.offset[0]
    u_right = right.fx * (x + right.offset[0]) / (depth_m + right.offset[2]) + right.cx
    return uv_centre[:, 0] - u_right


def disparity_errors(stereo, left, right, uv, dz, depth):
    rows = (int(uv[..., 1].min()) - 6, int(uv[..., 1].max()) + 7)
    found, _ = search_depth(row_image(left, rows), row_image(right, rows), uv, dz, np.ones(dz.shape, bool),
                            depth + 2.0, stereo, AlignmentOptions())
    centre = uv[:, (PATCH * PATCH) // 2]
    return centre_disparity_px(stereo, centre, found) - centre_disparity_px(stereo, centre, depth)


@pytest.fixture(scope="module")
def patches(kitti_demo):
    return lidar_patches(kitti_demo)


def test_ssd_minimum_agrees_with_lidar(patches) -> None:
    stereo, left, right, uv, dz, depth, car = patches
    assert len(depth) >= 300 and len(set(car)) >= 4
    err = disparity_errors(stereo, left, right, uv, dz, depth)
    within = np.abs(err) < 1.0
    per_car = {str(name): (int((car == name).sum()), round(float(within[car == name].mean()), 2)) for name in set(car)}
    print(f"\nreal frame: {len(depth)} patches on {len(per_car)} cars at >= {MIN_DEPTH_M} m: "
          f"{within.mean():.3f} within 1 px of the LiDAR disparity, median |error| "
          f"{np.median(np.abs(err)):.3f} px, median error {np.median(err):+.3f} px; per car {per_car}")
    assert within.mean() >= 0.55
    assert np.median(np.abs(err)) < 1.0


def test_a_shifted_right_image_fails_the_check(patches) -> None:
    """Control: the same check with the right image moved by 4 px finds the shift, not the LiDAR."""
    stereo, left, right, uv, dz, depth, car = patches
    err = disparity_errors(stereo, left, np.roll(right, 4, axis=1), uv, dz, depth)
    assert (np.abs(err) < 1.0).mean() < 0.2
    assert abs(np.median(err) + 4.0) < 1.0
