"""``stereo-rcnn oracle``: the geometry alone, on measurements derived from ground truth (docs/GEOMETRY.md section 3).

For each Car of the labels (truncation <= 0.3, occlusion <= 1, label box >= 25 px high) the
measurements a perfect network would give are derived from the 3D label:

- left / right boxes: the 8 corners projected with P2 / P3, their extent, clipped to the image;
- perspective and boundary keypoints: the training targets' own
  (:func:`geometry.kitti.label_keypoints.view_keypoints` in the left view, from the label boxes),
  so the oracle measures the geometry on what the network is trained to output;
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

from dataclasses import replace
from pathlib import Path

import numpy as np

from geometry.pipeline.alignment import AlignmentOptions
from geometry.boxes3d import corners_from_boxes
from geometry.calib import RectifiedStereo
from geometry.kitti.label_keypoints import occluder_mask, view_keypoints
from geometry.kitti.dataset import KittiFolder
from geometry.detections import Detections
from geometry.pipeline.estimator import EstimatorOptions
from geometry.iou3d import iou3d_pairs
from geometry.kitti.labels import KittiObject, labels_to_arrays
from geometry.pipeline.objects3d import estimate_objects
from geometry.projection import project_boxes

BUCKETS_M = ((0.0, 20.0), (20.0, 40.0), (40.0, 80.0))
MAX_TRUNCATION = 0.3
MAX_OCCLUSION = 1
MIN_HEIGHT_PX = 25.0


def truth_measurements(arr: dict[str, np.ndarray], sel: np.ndarray, stereo: RectifiedStereo,
                       image_size: tuple[int, int]) -> Detections:
    """The measurements a perfect network would output for the label rows ``sel`` of one frame.

    arr: ``labels_to_arrays`` of all the frame's labels (the others can occlude the selected ones);
    sel: (N,) row indices. Scores are 1, labels 1, dimensions and alpha those of the labels.
    """
    corners = corners_from_boxes(arr["location"], arr["dimensions"], arr["rotation_y"])
    bl, br = project_boxes(stereo, corners[sel], image_size)
    occ = occluder_mask(arr["type"], corners, stereo)
    kp_c, kp_u, bnd = view_keypoints(stereo.P2, corners[sel], arr["location"][sel], arr["bbox"][sel],
                                     arr["bbox"][occ], arr["location"][occ], int(image_size[0]))
    kp_u = np.where(kp_c >= 0, kp_u, np.nan)  # Detections spell "no keypoint" NaN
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


def format_oracle_table(result: dict) -> str:
    """The summary of :func:`run_oracle` as a table: one row per depth bucket and one over all objects."""
    rows = [f"{'range m':>9} {'n':>5} {'coarse|dz|':>10} {'aligned|dz|':>11} {'rect|dz|':>9} {'disp px':>8} {'IoU3d':>6}"]
    for b in [*result["buckets"], {**result["overall"], "range_m": ["all", ""]}]:
        lo, hi = b["range_m"]
        rows.append(f"{f'{lo}-{hi}':>9} {b['n']:>5} {_fmt(b['coarse_abs_dz_median'], '10.3f')} "
                    f"{_fmt(b['aligned_abs_dz_median'], '11.3f')} {_fmt(b['rectified_abs_dz_median'], '9.3f')} "
                    f"{_fmt(b['disparity_err_px_median'], '8.3f')} {_fmt(b['rectified_iou3d_mean'], '6.3f')}")
    return "".join(row + "\n" for row in rows)
