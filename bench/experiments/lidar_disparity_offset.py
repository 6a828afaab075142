"""How far the demo frame's image disparities are from its LiDAR scan's (tests/data/kitti_demo).

    python -m bench.experiments.lidar_disparity_offset [--min-depth 10] [--max-depth 40]

Independent of the alignment's code: per LiDAR point (rect, from Tr_velo_to_cam and R0_rect) at
``--min-depth``..``--max-depth`` m, 0.3 m or more above the road (rect y < 1.35 m: the road is
slanted within a patch) and within ``--max-angle`` degrees of straight ahead (the scan sweeps
while the car drives: the further to the side, the further in time from the image), a 9 x 9 grey
patch of the left image around the point's nearest pixel is matched in the right image along
the LiDAR's epipolar position, every 0.05 px over +-3 px of the LiDAR disparity (bilinear,
zero-mean NCC), parabola through the best three. A match counts when the left patch is textured
(grey std >= 6), the peak is clear (NCC >= 0.9), inside the search range, and the LiDAR points
in the patch lie within 2 % of the point's depth (one surface, not an edge). Prints the median
image-minus-LiDAR disparity per object kind (cars: the points in the hand-drawn car boxes of
``fit_lidar_boxes.py``; the rest: buildings, poles, parked vehicles' surroundings) and depth.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import cv2
import numpy as np

from geometry.calib import read_calib  # noqa: E402
from geometry.kitti.dataset import read_rgb  # noqa: E402

DEMO = Path(__file__).resolve().parents[2] / "tests" / "data" / "kitti_demo"
CAR_BOXES_PX = {"dark car, left kerb": (470, 180, 542, 235), "red car": (686, 180, 770, 255),
                "grey car, right": (735, 185, 905, 310), "blue SUV, right edge": (825, 190, 1242, 375),
                "teal car, far": (650, 178, 680, 212), "dark car, far right": (670, 178, 715, 225)}


def measure(demo: Path = DEMO, min_depth: float = 10.0, max_depth: float = 40.0, max_angle: float = 20.0,
            half: int = 4) -> dict[str, np.ndarray]:
    """Per kept point: 'err' (image minus LiDAR disparity, px), 'z', 'car' (bool), 'ncc'."""
    calib = read_calib(demo / "calib" / "srcnn_demo.txt")
    stereo = calib.stereo
    grey_l = cv2.cvtColor(read_rgb(demo / "image_2" / "srcnn_demo.png"), cv2.COLOR_RGB2GRAY).astype(np.float32)
    grey_r = cv2.cvtColor(read_rgb(demo / "image_3" / "srcnn_demo.png"), cv2.COLOR_RGB2GRAY).astype(np.float32)
    velo = np.fromfile(demo / "velodyne" / "srcnn_demo.bin", dtype=np.float32).reshape(-1, 4)[:, :3]
    m = calib.rect_from_velo()
    xyz = velo.astype(np.float64) @ m[:3, :3].T + m[:3, 3]
    xyz = xyz[xyz[:, 2] > 1.0]
    uv_l, uv_r = stereo.project_left(xyz), stereo.project_right(xyz)
    h, w = grey_l.shape
    angle = np.degrees(np.abs(np.arctan2(xyz[:, 0], xyz[:, 2])))
    use = ((xyz[:, 2] >= min_depth) & (xyz[:, 2] <= max_depth) & (xyz[:, 1] < 1.35) & (angle <= max_angle)
           & (uv_l[:, 0] >= half + 4) & (uv_l[:, 0] <= w - half - 5) & (uv_l[:, 1] >= half + 1)
           & (uv_l[:, 1] <= h - half - 2) & (uv_r[:, 0] >= half + 4))
    idx = np.flatnonzero(use)
    g = np.arange(-half, half + 1, dtype=np.float32)
    du, dv = (a.ravel() for a in np.meshgrid(g, g))
    shifts = np.arange(-3.0, 3.0001, 0.05, dtype=np.float32)
    ui, vi = np.rint(uv_l[idx, 0]).astype(int), np.rint(uv_l[idx, 1]).astype(int)
    lp = grey_l[vi[:, None] + dv.astype(int), ui[:, None] + du.astype(int)]          # (M, S)
    lz = lp - lp.mean(1, keepdims=True)
    lnorm = np.sqrt((lz * lz).sum(1))
    # the right position of the integer left pixel at the LiDAR depth (the patch's centre pixel,
    # not the point: it sits up to half a pixel away; rectified rows, so the row moves with u)
    d_lidar = uv_l[idx, 0] - uv_r[idx, 0]
    u0 = ui - d_lidar
    v0 = vi + (uv_r[idx, 1] - uv_l[idx, 1])
    mu = (u0[:, None, None] - shifts[None, :, None] + du[None, None, :]).astype(np.float32)   # (M, D, S)
    mv = np.broadcast_to((v0[:, None, None] + dv[None, None, :]).astype(np.float32), mu.shape)
    rp = cv2.remap(grey_r, mu.reshape(len(idx), -1), np.ascontiguousarray(mv).reshape(len(idx), -1),
                   cv2.INTER_LINEAR).reshape(mu.shape)
    rz = rp - rp.mean(2, keepdims=True)
    with np.errstate(invalid="ignore", divide="ignore"):
        ncc = np.einsum("mds,ms->md", rz, lz) / (np.sqrt((rz * rz).sum(2)) * lnorm[:, None])
    ncc = np.where(np.isfinite(ncc), ncc, -1.0)
    j = ncc.argmax(1)
    rows = np.arange(len(idx))
    jm, jp = np.clip(j - 1, 0, len(shifts) - 1), np.clip(j + 1, 0, len(shifts) - 1)
    c0, cm, cp = ncc[rows, j], ncc[rows, jm], ncc[rows, jp]
    den = cm - 2 * c0 + cp
    off = np.where(den < 0, 0.5 * (cm - cp) / np.where(den < 0, den, -1.0), 0.0)
    err = shifts[j] + np.clip(off, -0.5, 0.5) * 0.05      # image disparity minus the LiDAR's
    # one surface in the patch: the scan's other points projecting into it agree on the depth
    tree_uv, tree_z = uv_l[use], xyz[use, 2]
    flat = np.ones(len(idx), bool)
    order = np.argsort(tree_uv[:, 0])
    su, sz, sv = tree_uv[order, 0], tree_z[order], tree_uv[order, 1]
    lo = np.searchsorted(su, uv_l[idx, 0] - half)
    hi = np.searchsorted(su, uv_l[idx, 0] + half, side="right")
    for n, (a, b) in enumerate(zip(lo, hi)):
        near = np.abs(sv[a:b] - uv_l[idx[n], 1]) <= half
        flat[n] = np.all(np.abs(sz[a:b][near] - xyz[idx[n], 2]) <= 0.02 * xyz[idx[n], 2])
    keep = (lnorm / np.sqrt(du.size) >= 6.0) & (c0 >= 0.9) & (j > 0) & (j < len(shifts) - 1) & flat
    car = np.zeros(len(idx), bool)
    for x1, y1, x2, y2 in CAR_BOXES_PX.values():
        car |= (uv_l[idx, 0] >= x1) & (uv_l[idx, 0] <= x2) & (uv_l[idx, 1] >= y1) & (uv_l[idx, 1] <= y2)
    return {"err": err[keep], "z": xyz[idx[keep], 2], "car": car[keep], "ncc": c0[keep]}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--min-depth", type=float, default=10.0)
    ap.add_argument("--max-depth", type=float, default=40.0)
    ap.add_argument("--max-angle", type=float, default=20.0, help="degrees from straight ahead")
    args = ap.parse_args(argv)
    r = measure(min_depth=args.min_depth, max_depth=args.max_depth, max_angle=args.max_angle)
    print(f"{r['err'].size} matched points, image minus LiDAR disparity: median {np.median(r['err']):+.3f} px, "
          f"MAD {np.median(np.abs(r['err'] - np.median(r['err']))):.3f} px")
    for name, sel in (("cars", r["car"]), ("not cars", ~r["car"])):
        for lo, hi in ((args.min_depth, 20.0), (20.0, args.max_depth)):
            b = sel & (r["z"] >= lo) & (r["z"] < hi)
            if b.any():
                print(f"  {name:9s} {lo:4.0f}-{hi:2.0f} m  n {b.sum():4d}  median {np.median(r['err'][b]):+.3f} px")
    return 0


if __name__ == "__main__":
    sys.exit(main())
