"""``stereo-rcnn oracle``: the geometry alone, on measurements derived from ground truth (docs/GEOMETRY.md section 3).

For each Car of the labels (truncation <= 0.3, occlusion <= 1, label box >= 25 px high) the
measurements a perfect network would give are derived from the 3D label:

- left / right boxes: the 8 corners projected with P2 / P3, their extent, clipped to the image;
- perspective keypoint: the bottom corner nearest to the left camera, if its u lies strictly inside
  the left box (else none); boundary keypoints: the longest stretch of the object's u-extent not
  covered by a nearer Car/Van/Truck/Misc whose projected box overlaps the lower half of this one
  (sampled at 64 u positions);
- dimensions and alpha from the label.

``--noise-px`` adds Gaussian noise (sigma in pixels) to the box edges and keypoints; the noisy
boxes and keypoints are clipped to the image again, as a network's are, so an edge cut by the
border lands on it or a few pixels inside. ``--truncation-margins U V`` sets the estimator's
truncation margins (pixels; default 20 10, those of ``EstimatorOptions``) to measure them. With
``--depth-offset M`` both the estimator's initial depth and the alignment's start depth are
``z_true + s * M`` with a random sign ``s`` per object (so the alignment has to find the depth
even where the estimator would have); with 0 the estimator starts from the box disparity and the
alignment from the coarse box. Then estimator -> alignment -> rectify run on the images.

``--json`` writes ``{"objects": N, "overall": {...}, "buckets": [...]}``: per bucket of true depth
(0-20, 20-40, 40-80 m) the medians of |z - z_true| of the coarse, aligned and rectified boxes (rectify
holds z, so the last two agree), the median disparity error of the aligned depth
(``|f b / z - f b / z_true|``, pixels) and the mean 3D IoU of the rectified box with the label.
``overall`` holds the same over all objects plus counts of the statuses, and ``truncated`` the same
over the cars whose label says they are cut by the border (truncated > 0).
"""

from __future__ import annotations

import argparse
import json
from dataclasses import replace
from pathlib import Path

import numpy as np

from geometry.pipeline.alignment import AlignmentOptions
from geometry.boxes3d import corners_from_boxes
from geometry.calib import RectifiedStereo
from geometry.kitti.dataset import KittiFolder
from geometry.detections import Detections
from geometry.pipeline.estimator import EstimatorOptions
from geometry.iou3d import iou3d_pairs
from geometry.kitti.labels import KittiObject, labels_to_arrays
from geometry.pipeline.objects3d import estimate_objects

BUCKETS_M = ((0.0, 20.0), (20.0, 40.0), (40.0, 80.0))
OCCLUDER_TYPES = ("Car", "Van", "Truck", "Misc")
MAX_TRUNCATION = 0.3
MAX_OCCLUSION = 1
MIN_HEIGHT_PX = 25.0
_BOUNDARY_SAMPLES = 64


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--data", required=True, help="KITTI-layout folder with training/label_2")
    p.add_argument("--split", default=None, help="ImageSets name or list file (default: every frame)")
    p.add_argument("--depth-offset", type=float, default=0.0,
                   help="start the solvers this many metres from the true depth (random sign)")
    p.add_argument("--noise-px", type=float, default=0.0, help="Gaussian noise (px) on box edges and keypoints")
    p.add_argument("--seed", type=int, default=0, help="seed of the noise and of the offset signs")
    p.add_argument("--truncation-margins", type=float, nargs=2, metavar=("U", "V"), default=None,
                   help="estimator truncation margins in pixels (default: EstimatorOptions, 20 10)")
    p.add_argument("--max-frames", type=int, default=None, help="use at most this many frames of the split")
    p.add_argument("--surface", choices=("front", "box"), default="front",
                   help="the alignment's surface model: front (default) or box (the paper's SSD alone)")
    p.add_argument("--json", default=None, help="write the results as JSON to this path")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


def project_boxes(stereo: RectifiedStereo, corners: np.ndarray, image_size: tuple[int, int]
                  ) -> tuple[np.ndarray, np.ndarray]:
    """(N, 8, 3) corners -> left and right (N, 4) boxes, extents of the projections clipped to the image."""
    w, h = image_size
    hi = np.array([w - 1, h - 1, w - 1, h - 1], dtype=np.float64)
    out = []
    for uv in (stereo.project_left(corners), stereo.project_right(corners)):
        out.append(np.clip(np.concatenate([uv.min(1), uv.max(1)], axis=1), 0.0, hi))
    return out[0], out[1]


def perspective_keypoints(stereo: RectifiedStereo, corners: np.ndarray, boxes_left: np.ndarray
                          ) -> tuple[np.ndarray, np.ndarray]:
    """The nearest bottom corner if it projects strictly inside the left box: u (N,) (NaN = none)
    and corner (N,) int (-1 = none)."""
    n = corners.shape[0]
    cam = -stereo.left_translation
    dist = np.linalg.norm(corners[:, :4, [0, 2]] - cam[[0, 2]], axis=2)
    k = np.argmin(dist, axis=1)
    u = stereo.project_left(corners[np.arange(n), k])[:, 0]
    inside = (u > boxes_left[:, 0]) & (u < boxes_left[:, 2])
    return np.where(inside, u, np.nan), np.where(inside, k, -1)


def boundary_keypoints(boxes_left: np.ndarray, range_m: np.ndarray, occluder_boxes: np.ndarray,
                       occluder_range_m: np.ndarray) -> np.ndarray:
    """(N, 2) u of the left and right end of the longest visible stretch of each box.

    boxes_left: (N, 4); range_m: (N,) distance of each object; occluder_boxes: (M, 4) projected
    boxes of the possible occluders, occluder_range_m: (M,). An occluder hides a sample u of a box
    when it is nearer, covers u, and overlaps the box's lower half vertically.
    """
    n = boxes_left.shape[0]
    t = (np.arange(_BOUNDARY_SAMPLES) + 0.5) / _BOUNDARY_SAMPLES
    us = boxes_left[:, 0:1] + t[None, :] * (boxes_left[:, 2:3] - boxes_left[:, 0:1])  # (N, S)
    if occluder_boxes.shape[0]:
        mid = 0.5 * (boxes_left[:, 1] + boxes_left[:, 3])
        nearer = occluder_range_m[None, :] < range_m[:, None] - 1e-6
        v_overlap = (occluder_boxes[None, :, 1] < boxes_left[:, None, 3]) & (occluder_boxes[None, :, 3] > mid[:, None])
        covers = ((us[:, :, None] >= occluder_boxes[None, None, :, 0])
                  & (us[:, :, None] <= occluder_boxes[None, None, :, 2]))  # (N, S, M)
        hidden = np.any(covers & (nearer & v_overlap)[:, None, :], axis=2)
    else:
        hidden = np.zeros_like(us, dtype=bool)
    visible = ~hidden
    # Longest run of visible samples: a loop over the 64 sample positions, vectorised over objects.
    run = np.zeros(n, dtype=np.int64)
    best_len = np.zeros(n, dtype=np.int64)
    best_end = np.zeros(n, dtype=np.int64)
    for s in range(_BOUNDARY_SAMPLES):
        run = np.where(visible[:, s], run + 1, 0)
        longer = run > best_len
        best_len = np.where(longer, run, best_len)
        best_end = np.where(longer, s, best_end)
    step = (boxes_left[:, 2] - boxes_left[:, 0]) / _BOUNDARY_SAMPLES
    start = best_end - best_len + 1
    lo = np.where(start == 0, boxes_left[:, 0], boxes_left[:, 0] + start * step)
    hi = np.where(best_end == _BOUNDARY_SAMPLES - 1, boxes_left[:, 2], boxes_left[:, 0] + (best_end + 1) * step)
    return np.where(best_len[:, None] > 0, np.stack([lo, hi], axis=1), boxes_left[:, [0, 2]])


def truth_measurements(arr: dict[str, np.ndarray], sel: np.ndarray, stereo: RectifiedStereo,
                       image_size: tuple[int, int]) -> Detections:
    """The measurements a perfect network would output for the label rows ``sel`` of one frame.

    arr: ``labels_to_arrays`` of all the frame's labels (the others can occlude the selected ones);
    sel: (N,) row indices. Scores are 1, labels 1, dimensions and alpha those of the labels.
    """
    occ = np.isin(arr["type"], OCCLUDER_TYPES)
    corners_all = corners_from_boxes(arr["location"], arr["dimensions"], arr["rotation_y"])
    bl_all, br_all = project_boxes(stereo, corners_all, image_size)
    range_all = np.hypot(arr["location"][:, 0], arr["location"][:, 2])
    bl, br = bl_all[sel], br_all[sel]
    kp_u, kp_c = perspective_keypoints(stereo, corners_all[sel], bl)
    occ_idx = np.flatnonzero(occ)
    bnd = boundary_keypoints(bl, range_all[sel], bl_all[occ_idx], range_all[occ_idx])
    n = sel.size
    return Detections(scores=np.ones(n), labels=np.ones(n, dtype=np.int64), boxes_left=bl, boxes_right=br,
                      dimensions=arr["dimensions"][sel], alpha=arr["alpha"][sel], keypoint_u=kp_u,
                      keypoint_corner=kp_c, boundary_u=bnd)


def oracle_measurements(labels: list[KittiObject], stereo: RectifiedStereo, image_size: tuple[int, int],
                        rng: np.random.Generator, noise_px: float) -> tuple[Detections, dict[str, np.ndarray]]:
    """The detections a perfect network would output for the evaluated Cars of one frame, and
    the truth arrays of those Cars (``labels_to_arrays`` keys)."""
    arr = labels_to_arrays(labels)
    if len(labels) == 0:
        return Detections.empty(), arr
    height = arr["bbox"][:, 3] - arr["bbox"][:, 1]
    keep = ((arr["type"] == "Car") & (arr["truncated"] <= MAX_TRUNCATION) & (arr["occluded"] <= MAX_OCCLUSION)
            & (height >= MIN_HEIGHT_PX))
    sel = np.flatnonzero(keep)
    truth = {k: v[sel] for k, v in arr.items()}
    if sel.size == 0:
        return Detections.empty(), truth
    dets = truth_measurements(arr, sel, stereo, image_size)
    if noise_px > 0:
        n = sel.size
        dets = replace(dets, boxes_left=dets.boxes_left + rng.normal(0.0, noise_px, (n, 4)),
                       boxes_right=dets.boxes_right + rng.normal(0.0, noise_px, (n, 4)),
                       keypoint_u=dets.keypoint_u + rng.normal(0.0, noise_px, n),
                       boundary_u=dets.boundary_u + rng.normal(0.0, noise_px, (n, 2))).clipped(*image_size)
    return dets, truth


def _median(values: np.ndarray) -> float | None:
    values = values[np.isfinite(values)]
    return None if values.size == 0 else float(np.median(values))


def _mean(values: np.ndarray) -> float | None:
    values = values[np.isfinite(values)]
    return None if values.size == 0 else float(np.mean(values))


def summarise(rows: dict[str, np.ndarray]) -> dict:
    """Bucketed statistics (the ``--json`` keys of docs/GEOMETRY.md section 3) of the per-object arrays in ``rows``."""
    def stats(mask: np.ndarray) -> dict:
        return {"n": int(mask.sum()),
                "coarse_abs_dz_median": _median(np.abs(rows["z_coarse"] - rows["z_true"])[mask]),
                "aligned_abs_dz_median": _median(np.abs(rows["z_aligned"] - rows["z_true"])[mask]),
                "rectified_abs_dz_median": _median(np.abs(rows["z_rectified"] - rows["z_true"])[mask]),
                "disparity_err_px_median": _median(rows["disparity_err_px"][mask]),
                "rectified_iou3d_mean": _mean(rows["iou3d"][mask])}

    z = rows["z_true"]
    buckets = [{"range_m": [lo, hi], **stats((z >= lo) & (z < hi))} for lo, hi in BUCKETS_M]
    overall = stats(np.ones_like(z, dtype=bool))
    overall["start_abs_dz_median"] = _median(np.abs(rows["z_start"] - z))
    overall["aligned_fraction"] = _mean(rows["aligned"].astype(np.float64))
    statuses, counts = np.unique(rows["status"], return_counts=True)
    overall["estimator_status"] = {str(s): int(c) for s, c in zip(statuses, counts)}
    statuses, counts = np.unique(rows["align_status"], return_counts=True)
    overall["align_status"] = {str(s): int(c) for s, c in zip(statuses, counts)}
    if "truncated" in rows:
        overall["truncated"] = stats(rows["truncated"] > 0)
    return {"objects": int(z.size), "overall": overall, "buckets": buckets}


def run_oracle(data: str | Path, split: str | None = None, depth_offset: float = 0.0, noise_px: float = 0.0,
               seed: int = 0, max_frames: int | None = None, progress: bool = True,
               alignment_options: AlignmentOptions = AlignmentOptions(),
               estimator_options: EstimatorOptions = EstimatorOptions()) -> dict:
    """Run the oracle check over a dataset folder and return the JSON-ready summary."""
    from tqdm import tqdm

    if depth_offset < 0 or noise_px < 0:
        raise ValueError("--depth-offset and --noise-px must be >= 0")
    folder = KittiFolder(data)
    if not folder.has_labels():
        raise ValueError(f"{data}: no training/label_2 folder: the oracle needs labels")
    ids = folder.split_ids(split)
    if max_frames is not None:
        ids = ids[:max_frames]
    if not ids:
        raise ValueError(f"{data}: the split has no frames")
    rng = np.random.default_rng(seed)
    keys = ("z_true", "z_start", "z_coarse", "z_aligned", "z_rectified", "disparity_err_px", "iou3d")
    rows: dict[str, list] = {k: [] for k in (*keys, "aligned", "status", "align_status", "truncated")}
    for frame_id in tqdm(ids, desc="oracle", unit="frame", disable=not progress):
        left = folder.read_left(frame_id)
        right = folder.read_right(frame_id)
        stereo = folder.calib(frame_id).stereo
        size = (left.shape[1], left.shape[0])
        dets, truth = oracle_measurements(folder.labels(frame_id), stereo, size, rng, noise_px)
        n = len(dets)
        if n == 0:
            continue
        z_true = truth["location"][:, 2]
        if depth_offset > 0:
            z_start = z_true + depth_offset * rng.choice([-1.0, 1.0], n)
            objs = estimate_objects(dets, stereo, left, right, z_init_m=z_start, z_start_m=z_start,
                                    alignment_options=alignment_options, estimator_options=estimator_options)
        else:
            objs = estimate_objects(dets, stereo, left, right, alignment_options=alignment_options,
                                    estimator_options=estimator_options)
            z_start = objs.depth_coarse
        z_final = objs.location[:, 2]
        fb = stereo.fx * stereo.baseline_m
        pred = np.concatenate([objs.location, objs.dimensions, objs.rotation_y[:, None]], axis=1)
        gt = np.concatenate([truth["location"], truth["dimensions"], truth["rotation_y"][:, None]], axis=1)
        iou = np.full(n, np.nan)
        ok = np.all(np.isfinite(pred), axis=1)
        if ok.any():
            iou[ok] = iou3d_pairs(pred[ok], gt[ok])
        for k, v in (("z_true", z_true), ("z_start", z_start), ("z_coarse", objs.depth_coarse),
                     ("z_aligned", z_final), ("z_rectified", z_final),
                     ("disparity_err_px", np.abs(fb / z_final - fb / z_true)), ("iou3d", iou),
                     ("aligned", objs.aligned), ("status", objs.status), ("align_status", objs.align_status),
                     ("truncated", truth["truncated"])):
            rows[k].append(np.asarray(v))
    if not rows["z_true"]:
        raise ValueError(f"{data}: no Car passes the oracle's filter (truncation <= 0.3, occlusion <= 1, "
                         f"height >= 25 px)")
    return summarise({k: np.concatenate(v) for k, v in rows.items()})


def _fmt(v: float | None, spec: str) -> str:
    return "-" if v is None else format(v, spec)


def run(args: argparse.Namespace) -> int:
    options = EstimatorOptions()
    if args.truncation_margins is not None:
        u, v = args.truncation_margins
        if u < 0 or v < 0:
            raise ValueError("--truncation-margins must be >= 0")
        options = EstimatorOptions(truncation_margin_u_px=u, truncation_margin_v_px=v)
    result = run_oracle(args.data, args.split, args.depth_offset, args.noise_px, args.seed, args.max_frames,
                        progress=not args.no_progress, alignment_options=AlignmentOptions(surface=args.surface),
                        estimator_options=options)
    print(f"oracle: {result['objects']} cars, depth offset {args.depth_offset} m, noise {args.noise_px} px")
    print(f"{'range m':>9} {'n':>5} {'coarse|dz|':>10} {'aligned|dz|':>11} {'rect|dz|':>9} {'disp px':>8} {'IoU3d':>6}")
    for b in [*result["buckets"], {**result["overall"], "range_m": ["all", ""]}]:
        lo, hi = b["range_m"]
        print(f"{f'{lo}-{hi}':>9} {b['n']:>5} {_fmt(b['coarse_abs_dz_median'], '10.3f')} "
              f"{_fmt(b['aligned_abs_dz_median'], '11.3f')} {_fmt(b['rectified_abs_dz_median'], '9.3f')} "
              f"{_fmt(b['disparity_err_px_median'], '8.3f')} {_fmt(b['rectified_iou3d_mean'], '6.3f')}")
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=2) + "\n")
    return 0
