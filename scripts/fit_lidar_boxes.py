"""Fit tight 3D car boxes to the LiDAR scan of the real demo frame (tests/data/kitti_demo).

    python scripts/fit_lidar_boxes.py [--out tests/data/kitti_demo/label_2/srcnn_demo.txt]

Writes KITTI label_2 lines (the boxes a LiDAR annotator would draw), used by the real-frame check
of the dense alignment (tests/geometry/pipeline/test_real_frame_alignment.py). Per car (a hand-drawn seed
box in the left image, below):

1. the road: a plane ``y = a x + b z + c`` fitted (least squares, two rounds with a 0.1 m outlier
   cut) to the points with rect y > 1.3 m inside the car's seed box widened by 150 px downwards;
2. the car's points: LiDAR points projecting into the seed box, 0.15 m above the road and 0.3 m
   below the car's top, in the nearest depth cluster (the largest BEV component within 5 m of the
   nearest 5th-percentile point, 0.5 m linking distance);
3. yaw: along the street (rotation_y = -pi/2, the camera's z axis): the street is straight and
   every car of the frame is parked along it or drives on it; where a car's side is seen, its
   points confirm it (the red car's left side: x = 1.83-1.86 m over 2 m of depth, under a degree),
   while L-shape fits (Zhang et al., IV 2017) on these partial, one-and-a-half-face views swung by
   up to 10 degrees with the curved rear faces;
4. faces: along each box axis, the face towards the sensor at the 1st percentile of the points
   (the tight box: its visible faces touch the nearest body points), the far face at the 99th
   percentile or, when fewer than the car's typical extent is seen (3.9 m long, 1.62 m wide; the
   far sides are hidden), at that extent behind the near face;
5. height: from the road plane under the box centre to the 1st percentile of the points' y.

bbox: the projected 3D box clipped to the image; truncated: the fraction of that projection
outside the image; occluded: the fraction of it covered by the projections of nearer boxes,
< 0.05 -> 0, < 2/3 -> 1, else 2 (box projections cover more than the cars do, so "largely
occluded" starts at two thirds of the box).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from geometry.boxes3d import alpha_from_ry, corners_from_boxes, wrap_angle
from geometry.calib import read_calib
from geometry.kitti.labels import KittiObject, write_labels

DEMO = Path(__file__).resolve().parents[1] / "tests" / "data" / "kitti_demo"
SEED_BOXES_PX = {"dark car, left kerb": (470, 180, 542, 235), "red car": (686, 180, 770, 255),
                 "grey car, right": (735, 185, 905, 310), "blue SUV, right edge": (825, 190, 1242, 375),
                 "teal car, far": (650, 178, 680, 212), "dark car, far right": (670, 178, 715, 225)}
TYPICAL_LW = (3.9, 1.62)


def load_points(demo: Path):
    calib = read_calib(demo / "calib" / "srcnn_demo.txt")
    velo = np.fromfile(demo / "velodyne" / "srcnn_demo.bin", dtype=np.float32).reshape(-1, 4)[:, :3]
    m = calib.rect_from_velo()
    xyz = velo.astype(np.float64) @ m[:3, :3].T + m[:3, 3]
    xyz = xyz[xyz[:, 2] > 1.0]
    return calib, xyz, calib.stereo.project_left(xyz)


def road_plane(xyz, uv, box):
    x1, y1, x2, y2 = box
    sel = (uv[:, 0] >= x1 - 50) & (uv[:, 0] <= x2 + 50) & (uv[:, 1] >= y1) & (uv[:, 1] <= y2 + 150) & (xyz[:, 1] > 1.3)
    p = xyz[sel]
    keep = np.ones(len(p), bool)
    for _ in range(2):
        a = np.c_[p[keep, 0], p[keep, 2], np.ones(keep.sum())]
        coef = np.linalg.lstsq(a, p[keep, 1], rcond=None)[0]
        keep = np.abs(np.c_[p[:, 0], p[:, 2], np.ones(len(p))] @ coef - p[:, 1]) < 0.1
    return coef  # y = a x + b z + c


def nearest_cluster(p, link=0.5):
    z_near = np.percentile(p[:, 2], 5)
    p = p[(p[:, 2] >= z_near - 0.5) & (p[:, 2] <= z_near + 5.0)]
    bev = p[:, [0, 2]]
    label = -np.ones(len(p), int)
    cur = 0
    for i in range(len(p)):  # flood fill over a few hundred points
        if label[i] >= 0:
            continue
        stack, label[i] = [i], cur
        while stack:
            j = stack.pop()
            nb = np.flatnonzero((label < 0) & (np.linalg.norm(bev - bev[j], axis=1) < link))
            label[nb] = cur
            stack.extend(nb.tolist())
        cur += 1
    return p[label == np.bincount(label).argmax()]


def inside_boxes(xyz, boxes, margin=0.2):
    """(M,) bool: the point lies inside one of the fitted boxes (BEV, enlarged by ``margin``)."""
    out = np.zeros(len(xyz), bool)
    for loc, hwl, ry in boxes:
        c, s = np.cos(ry), np.sin(ry)
        dx, dz = xyz[:, 0] - loc[0], xyz[:, 2] - loc[2]
        lx, lz = c * dx - s * dz, s * dx + c * dz
        out |= (np.abs(lx) <= hwl[2] / 2 + margin) & (np.abs(lz) <= hwl[1] / 2 + margin)
    return out


def fit_box(xyz, uv, box, taken):
    x1, y1, x2, y2 = box
    coef = road_plane(xyz, uv, box)
    road_y = np.c_[xyz[:, 0], xyz[:, 2], np.ones(len(xyz))] @ coef
    sel = (uv[:, 0] >= x1) & (uv[:, 0] <= x2) & (uv[:, 1] >= y1) & (uv[:, 1] <= y2) & (xyz[:, 1] < road_y - 0.15)
    sel &= ~inside_boxes(xyz, taken)  # a car seen behind another: not the nearer car's points
    p = nearest_cluster(xyz[sel])
    bev = p[:, [0, 2]]
    th = 0.0  # along the street: see the module's docstring
    axes = np.array([[np.cos(th), np.sin(th)], [-np.sin(th), np.cos(th)]])
    coords = bev @ axes.T
    lo, hi = np.percentile(coords, 1, axis=0), np.percentile(coords, 99, axis=0)
    ext = hi - lo
    # the heading is the axis along which the car is longer; it is along the road here (z) for all
    # parked and driving cars of the frame, which resolves short, one-face views
    along_z = np.abs(axes[:, 1])
    long_axis = int(np.argmax(along_z))
    typical = np.where(np.arange(2) == long_axis, TYPICAL_LW[0], TYPICAL_LW[1])
    sensor = np.zeros(2) @ axes.T
    near_low = np.abs(lo - sensor) < np.abs(hi - sensor)
    lo2 = np.where(ext < typical, np.where(near_low, lo, hi - typical), lo)
    hi2 = np.where(ext < typical, np.where(near_low, lo + typical, hi), hi)
    centre = 0.5 * (lo2 + hi2) @ axes
    size = hi2 - lo2
    l, w = size[long_axis], size[1 - long_axis]
    heading = axes[long_axis]  # (x, z) direction of the length
    ry = wrap_angle(np.arctan2(-heading[1], heading[0]))  # x' = c x, z' = -s x (geometry.boxes3d)
    top = np.percentile(p[:, 1], 1)
    bottom = coef @ [centre[0], centre[1], 1.0]
    return np.array([centre[0], bottom, centre[1]]), np.array([bottom - top, w, l]), float(ry), len(p)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=str(DEMO / "label_2" / "srcnn_demo.txt"))
    args = ap.parse_args(argv)
    calib, xyz, uv = load_points(DEMO)
    w_img, h_img = 1242, 375
    fits = []
    for name, box in SEED_BOXES_PX.items():  # in this order: a car behind another comes after it
        loc, hwl, ry, n = fit_box(xyz, uv, box, [(f[1], f[2], f[3]) for f in fits])
        fits.append((name, np.round(loc, 2), np.round(hwl, 2), round(ry, 2), n))
    locs = np.array([f[1] for f in fits])
    corners = corners_from_boxes(locs, np.array([f[2] for f in fits]), np.array([f[3] for f in fits]))
    puv = calib.stereo.project_left(corners)
    raw = np.concatenate([puv.min(1), puv.max(1)], 1)
    clip = np.clip(raw, 0, [w_img - 1, h_img - 1, w_img - 1, h_img - 1])
    area = lambda b: np.maximum(b[:, 2] - b[:, 0], 0) * np.maximum(b[:, 3] - b[:, 1], 0)  # noqa: E731
    trunc = 1.0 - area(clip) / np.maximum(area(raw), 1e-9)
    rng_m = np.hypot(locs[:, 0], locs[:, 2])
    labels = []
    for i, (name, loc, hwl, ry, n) in enumerate(fits):
        # occluded: the fraction of the projection covered by nearer boxes (sampled on a 40x40 grid)
        gu, gv = np.meshgrid(np.linspace(clip[i, 0], clip[i, 2], 40), np.linspace(clip[i, 1], clip[i, 3], 40))
        covered = np.zeros(gu.shape, bool)
        for j in np.flatnonzero(rng_m < rng_m[i] - 1.0):
            covered |= (gu >= clip[j, 0]) & (gu <= clip[j, 2]) & (gv >= clip[j, 1]) & (gv <= clip[j, 3])
        occl = 0 if covered.mean() < 0.05 else (1 if covered.mean() < 2 / 3 else 2)
        alpha = round(float(alpha_from_ry(ry, loc[0], loc[2])), 2)
        labels.append(KittiObject("Car", round(float(trunc[i]), 2), int(occl), alpha,
                                  tuple(round(float(v), 2) for v in clip[i]), tuple(float(v) for v in hwl),
                                  tuple(float(v) for v in loc), float(ry)))
        print(f"{name:22s} {n:4d} pts  loc {loc}  hwl {hwl}  ry {ry:+.2f}  trunc {trunc[i]:.2f}  "
              f"covered {covered.mean():.2f}  occl {occl}")
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    write_labels(out, labels)
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
