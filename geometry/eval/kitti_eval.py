"""KITTI object-detection metrics: AP 2D, AOS, BEV and 3D at R11 and R40, and stereo AP.

The semantics are those of the official KITTI devkit (``cpp/evaluate_object.cpp``); where the
widespread Python port (traveller59's kitti-object-eval-python, second.pytorch ``eval.py``)
differs, this module follows the C++ devkit. docs/EVALUATION.md lists each point.

Per class and difficulty, every ground-truth object is *valid* (counts for recall), *ignored*
(a neighbouring class such as Van for Car, or outside the difficulty: it may absorb a detection,
which is then neither TP nor FP) or *not evaluated* (other classes). Detections whose 2D height
is under the difficulty's minimum are ignored too. The devkit's two passes are reproduced:

1. match greedily, ground truth in file order, each taking the highest-scoring free detection
   with overlap > threshold; the scores of the true positives give 41 score thresholds, one per
   1/40 of recall (:func:`sample_thresholds`);
2. for each threshold, drop the detections scoring below it and match again, now each ground
   truth taking the free detection with the *largest overlap* (a non-ignored one before an
   ignored one); unmatched detections inside a DontCare region are not false positives.

Precision at the thresholds is made monotone (max to the right); R11 averages the 41-slot curve
at slots 0, 4, ..., 40, R40 at slots 1..40. All numbers are percentages.

Stereo AP (paper table 1): a detection matches a ground truth only if both its left box and its
right box overlap the object's left and right boxes by more than the threshold; the overlap used
for ranking candidates is the smaller of the two IoUs. KITTI labels carry no right box, so the
ground truth's right box is its 3D box projected with P3 and clipped to the image
(:func:`right_boxes_from_labels`).

Vectorisation: overlaps are computed for all (detection, ground truth) pairs of all frames at
once; the greedy matching loops over the ground-truth slot of a frame (at most a few tens) with
every frame and every threshold of a chunk processed together as (frames, thresholds,
detections) arrays.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterable, Sequence

import numpy as np
from tqdm import tqdm

from geometry.boxes3d import corners_from_boxes
from geometry.kitti.dataset import DatasetError, KittiFolder
from geometry.errors import GeometryError, KittiFormatError
from geometry.iou3d import bev_from_box3d, bev_iou_pairs, iou2d_pairs, iou3d_pairs
from geometry.kitti.labels import KittiObject, labels_to_arrays, read_labels
from geometry.shapes import check_shape

# --- devkit parameters -----------------------------------------------------------------------
DIFFICULTIES = ("easy", "moderate", "hard")
MIN_HEIGHT_PX = (40, 25, 25)
MAX_OCCLUSION = (0, 1, 2)
MAX_TRUNCATION = (0.15, 0.3, 0.5)
N_SAMPLE_PTS = 41
# Placeholder alpha of a result line without orientation: the devkit then skips AOS entirely.
_INVALID_ALPHA = -10.0
# Depth (m) below which a ground-truth corner is projected as if it were at this depth when
# building right boxes: only heavily truncated objects reach it.
_MIN_PROJECTION_DEPTH_M = 0.1
# Upper bound on (frames x thresholds x detections) elements per matching chunk.
_CHUNK_ELEMENTS = 1 << 20
_PAIR_FRAME_CHUNK = 512


@dataclass(frozen=True)
class ClassSpec:
    """Evaluation parameters of one class.

    overlap_2d: IoU threshold of AP 2D (and of stereo AP); overlap_3d_strict / overlap_3d_loose:
    the two thresholds reported for BEV and 3D (the devkit's and the Python port's second set).
    neighbour: the ground-truth class ignored (neither TP nor FP) when evaluating this one.
    """

    name: str
    overlap_2d: float
    overlap_3d_strict: float
    overlap_3d_loose: float
    neighbour: str | None


CLASS_SPECS: dict[str, ClassSpec] = {
    "Car": ClassSpec("Car", 0.7, 0.7, 0.5, "Van"),
    "Pedestrian": ClassSpec("Pedestrian", 0.5, 0.5, 0.25, "Person_sitting"),
    "Cyclist": ClassSpec("Cyclist", 0.5, 0.5, 0.25, None),
}


def _fmt_thr(value: float) -> str:
    return f"{value:g}"


def metric_keys(spec: ClassSpec) -> list[str]:
    """The keys of one class's ``R40``/``R11`` dicts, in the order of docs/EVALUATION.md."""
    o2, hi, lo = map(_fmt_thr, (spec.overlap_2d, spec.overlap_3d_strict, spec.overlap_3d_loose))
    return [f"2d@{o2}", "aos", f"bev@{hi}", f"bev@{lo}", f"3d@{hi}", f"3d@{lo}", f"stereo2d@{o2}"]


# --- AP arithmetic ---------------------------------------------------------------------------
def sample_thresholds(tp_scores: np.ndarray, n_gt: int) -> np.ndarray:
    """The devkit's ``getThresholds``: score thresholds at recall steps of 1/40.

    tp_scores: (K,) scores of the true positives of pass 1; n_gt: number of valid ground-truth
    objects. Returns (T,) float64 scores, T <= 41, in decreasing order. Going down the sorted
    scores, a score is kept when its recall ``(i+1)/n_gt`` is at least as close to the current
    recall step as the next score's recall; the float arithmetic is the devkit's (the step is
    accumulated by repeated addition of 1/40).
    """
    scores = np.sort(np.asarray(tp_scores, dtype=np.float64).ravel())[::-1]
    n = scores.size
    if n == 0 or n_gt <= 0:
        return np.zeros(0, dtype=np.float64)
    i = np.arange(n)
    l_recall = (i + 1.0) / float(n_gt)
    r_recall = np.where(i < n - 1, (i + 2.0) / float(n_gt), l_recall)
    is_last = i == n - 1
    kept: list[int] = []
    current = 0.0
    start = 0
    step = 1.0 / (N_SAMPLE_PTS - 1.0)
    # One iteration per recall step (<= 41), each a vector test over the remaining scores.
    while start < n and len(kept) < N_SAMPLE_PTS:
        take = ~((r_recall[start:] - current) < (current - l_recall[start:])) | is_last[start:]
        pos = start + int(np.argmax(take))  # is_last guarantees a hit
        kept.append(pos)
        current += step
        start = pos + 1
    return scores[np.array(kept, dtype=np.int64)]


def interpolate_precision(values: np.ndarray) -> np.ndarray:
    """(41,) precision (or orientation similarity) per slot -> max over the slots to the right."""
    values = np.asarray(values, dtype=np.float64)
    return np.maximum.accumulate(values[::-1])[::-1]


def average_precision(curve: np.ndarray, sampling: str) -> float:
    """AP in percent from a 41-slot interpolated curve: ``R11`` (slots 0, 4, ..., 40) or ``R40``
    (slots 1..40)."""
    curve = np.asarray(curve, dtype=np.float64)
    check_shape(curve, (N_SAMPLE_PTS,), "curve")
    if sampling == "R11":
        return float(curve[0::4].sum() / 11.0 * 100.0)
    if sampling == "R40":
        return float(curve[1:].sum() / 40.0 * 100.0)
    raise ValueError(f"sampling must be 'R11' or 'R40', got {sampling!r}")


# --- frames as concatenated arrays ----------------------------------------------------------
@dataclass
class _Objects:
    """Objects of all frames, concatenated; frame f holds rows offsets[f]:offsets[f+1]."""

    offsets: np.ndarray  # (F+1,) int64
    frame: np.ndarray  # (N,) int64
    type_lower: np.ndarray  # (N,) object (str)
    truncated: np.ndarray  # (N,)
    occluded: np.ndarray  # (N,) int64
    alpha: np.ndarray  # (N,) rad
    bbox: np.ndarray  # (N, 4) left-image pixels
    box3d: np.ndarray  # (N, 7) x y z h w l ry, rect, bottom centre
    score: np.ndarray  # (N,) (nan for ground truth)
    right: np.ndarray | None  # (N, 4) right-image pixels, or None

    @classmethod
    def stack(cls, frames: Sequence[Sequence[KittiObject]], keep: Callable[[KittiObject], bool],
              right: Sequence[np.ndarray] | None) -> "_Objects":
        """Concatenate the objects for which ``keep`` holds; ``right[f]``: (len(frames[f]), 4)."""
        flat: list[KittiObject] = []
        counts = np.zeros(len(frames), dtype=np.int64)
        rights: list[np.ndarray] = []
        for f, objs in enumerate(frames):
            mask = np.array([keep(o) for o in objs], dtype=bool)
            flat.extend(o for o, m in zip(objs, mask) if m)
            counts[f] = int(mask.sum())
            if right is not None:
                rights.append(np.asarray(right[f], dtype=np.float64).reshape(-1, 4)[mask] if mask.size
                              else np.zeros((0, 4)))
        arr = labels_to_arrays(flat)
        offsets = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
        dims = arr["dimensions"]
        box3d = np.concatenate([arr["location"], dims, arr["rotation_y"][:, None]], axis=1)
        return cls(
            offsets=offsets, frame=np.repeat(np.arange(len(frames)), counts),
            type_lower=np.array([t.lower() for t in arr["type"]], dtype=object),
            truncated=arr["truncated"], occluded=arr["occluded"], alpha=arr["alpha"], bbox=arr["bbox"],
            box3d=box3d.reshape(-1, 7), score=arr["score"],
            right=np.concatenate([np.zeros((0, 4)), *rights], axis=0) if right is not None else None)

    def __len__(self) -> int:
        return int(self.offsets[-1])


def _frame_pairs(off_a: np.ndarray, off_b: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """All within-frame pairs: (P,) global row of a, (P,) global row of b, (F+1,) pair offsets."""
    na, nb = np.diff(off_a), np.diff(off_b)
    npair = na * nb
    pair_off = np.concatenate([[0], np.cumsum(npair)]).astype(np.int64)
    frame = np.repeat(np.arange(na.size), npair)
    k = np.arange(pair_off[-1]) - pair_off[frame]
    nb_f = np.maximum(nb[frame], 1)
    return off_a[frame] + k // nb_f, off_b[frame] + k % nb_f, pair_off


# --- ground-truth right boxes ------------------------------------------------------------------
def right_boxes_from_labels(objects: Sequence[KittiObject], P3: np.ndarray,
                            image_size: tuple[int, int] | None) -> np.ndarray:
    """Right-image boxes of labelled objects: the 3D box projected with P3, then clipped.

    objects: N labels (bottom-centre location in ``rect``, dimensions h w l, rotation_y).
    P3: (3, 4) right camera projection from ``rect``. image_size: (W, H) of the right image; the
    box is clipped to ``[0, W-1] x [0, H-1]`` as KITTI's left boxes are (None: no clipping).
    Corners closer than 0.1 m are projected as if at 0.1 m. Returns (N, 4) float64 x1 y1 x2 y2.
    DontCare rows (placeholder 3D boxes) get meaningless boxes; the evaluation never uses them.
    """
    P3 = np.asarray(P3, dtype=np.float64)
    check_shape(P3, (3, 4), "P3")
    if not objects:
        return np.zeros((0, 4), dtype=np.float64)
    arr = labels_to_arrays(objects)
    corners = corners_from_boxes(arr["location"], arr["dimensions"], arr["rotation_y"])  # (N, 8, 3)
    uvw = corners @ P3[:, :3].T + P3[:, 3]
    depth = np.maximum(uvw[..., 2:3], _MIN_PROJECTION_DEPTH_M)
    uv = uvw[..., :2] / depth
    box = np.concatenate([uv.min(axis=1), uv.max(axis=1)], axis=1)
    if image_size is not None:
        w, h = image_size
        box[:, [0, 2]] = np.clip(box[:, [0, 2]], 0.0, w - 1.0)
        box[:, [1, 3]] = np.clip(box[:, [1, 3]], 0.0, h - 1.0)
    return box


def _p3_of(calib: Any) -> np.ndarray:
    if hasattr(calib, "P3"):
        return np.asarray(calib.P3, dtype=np.float64)
    return np.asarray(calib, dtype=np.float64)


# --- the matching -----------------------------------------------------------------------------
@dataclass
class _Config:
    key: str  # e.g. "bev@0.7"
    overlap: str  # which pair overlap: 2d, bev, 3d, stereo
    min_overlap: float
    aos: bool


def _local_rank(frame_of_kept: np.ndarray) -> np.ndarray:
    """(K,) frame ids (non-decreasing) of kept rows -> (K,) position of each within its frame."""
    return np.arange(frame_of_kept.size) - np.searchsorted(frame_of_kept, frame_of_kept, side="left")


def _chunks(sizes_d: np.ndarray, sizes_g: np.ndarray, depth: int) -> list[np.ndarray]:
    """Group loop frames (sorted by size) into chunks of at most _CHUNK_ELEMENTS elements."""
    order = np.lexsort((sizes_g, sizes_d))
    chunks: list[np.ndarray] = []
    start = 0
    while start < order.size:
        end = start + 1
        dmax = sizes_d[order[start]]
        while end < order.size:
            dmax = max(dmax, sizes_d[order[end]])
            if (end + 1 - start) * depth * dmax > _CHUNK_ELEMENTS:
                break
            end += 1
        chunks.append(order[start:end])
        start = end
    return chunks


def _precision_curves(cfg: _Config, ov: np.ndarray, pa: np.ndarray, pb: np.ndarray,
                      dc_hit: np.ndarray, ign_gt: np.ndarray, ign_det: np.ndarray,
                      gts: _Objects, dets: _Objects, n_gt: int, compute_aos: bool
                      ) -> tuple[np.ndarray, np.ndarray | None]:
    """One (class, difficulty, metric, threshold): (41,) interpolated precision and AOS curves.

    ov: (P,) overlaps of the pairs (pa[i] detection row, pb[i] ground-truth row); dc_hit: (Nd,)
    the detection overlaps a DontCare region by more than the threshold; ign_gt (Ng,) and ign_det
    (Nd,) in {0 valid, 1 ignored, -1 not evaluated}.
    """
    want_aos = cfg.aos and compute_aos
    ok = (ov > cfg.min_overlap) & (ign_det[pa] != -1) & (ign_gt[pb] != -1)
    # Only ground truth with a candidate and detections with a candidate take part in the greedy
    # loop; the rest contribute constants (valid GT without candidate: a FN; detection without
    # candidate: a FP unless ignored or in DontCare).
    gt_keep = np.zeros(len(gts), dtype=bool)
    gt_keep[pb[ok]] = True
    det_keep = np.zeros(len(dets), dtype=bool)
    det_keep[pa[ok]] = True
    gk, dk = np.flatnonzero(gt_keep), np.flatnonzero(det_keep)
    loop_frames = np.unique(gts.frame[gk])
    row_of_frame = np.full(len(gts.offsets) - 1, -1, dtype=np.int64)
    row_of_frame[loop_frames] = np.arange(loop_frames.size)
    g_row, g_loc = row_of_frame[gts.frame[gk]], _local_rank(gts.frame[gk])
    d_row, d_loc = row_of_frame[dets.frame[dk]], _local_rank(dets.frame[dk])
    n_rows = loop_frames.size
    size_g = np.bincount(g_row, minlength=n_rows)
    size_d = np.bincount(d_row, minlength=n_rows)
    gt_local = np.full(len(gts), -1, dtype=np.int64)
    gt_local[gk] = g_loc
    det_local = np.full(len(dets), -1, dtype=np.int64)
    det_local[dk] = d_loc
    okp = np.flatnonzero(ok)
    p_row = row_of_frame[dets.frame[pa[okp]]]

    def padded(rows: np.ndarray) -> dict[str, np.ndarray]:
        """Dense (B, D, G) overlaps and per-slot attributes of the frames ``rows``."""
        b = rows.size
        dmax, gmax = int(size_d[rows].max()), int(size_g[rows].max())
        pos = np.full(n_rows, -1, dtype=np.int64)
        pos[rows] = np.arange(b)
        out = {
            "ov": np.zeros((b, dmax, gmax)), "ign_gt": np.full((b, gmax), -1, dtype=np.int64),
            "gt_alpha": np.zeros((b, gmax)), "ign_det": np.full((b, dmax), -1, dtype=np.int64),
            "score": np.full((b, dmax), -np.inf), "det_alpha": np.zeros((b, dmax)),
            "dc": np.zeros((b, dmax), dtype=bool),
        }
        sel = okp[pos[p_row] >= 0]
        out["ov"][pos[row_of_frame[dets.frame[pa[sel]]]], det_local[pa[sel]], gt_local[pb[sel]]] = ov[sel]
        gs = gk[pos[g_row] >= 0]
        gr, gl = pos[row_of_frame[gts.frame[gs]]], gt_local[gs]
        out["ign_gt"][gr, gl] = ign_gt[gs]
        out["gt_alpha"][gr, gl] = gts.alpha[gs]
        ds = dk[pos[d_row] >= 0]
        dr, dl = pos[row_of_frame[dets.frame[ds]]], det_local[ds]
        out["ign_det"][dr, dl] = ign_det[ds]
        out["score"][dr, dl] = dets.score[ds]
        out["det_alpha"][dr, dl] = dets.alpha[ds]
        out["dc"][dr, dl] = dc_hit[ds]
        return out

    # Pass 1: scores of the true positives (highest-scoring candidate per ground truth).
    tp_scores: list[np.ndarray] = []
    chunks = _chunks(size_d, size_g, 1) if n_rows else []
    for rows in chunks:
        c = padded(rows)
        b = rows.size
        assigned = np.zeros(c["ign_det"].shape, dtype=bool)
        active = c["ign_det"] != -1
        bidx = np.arange(b)
        for g in range(c["ign_gt"].shape[1]):
            cand = (c["ov"][:, :, g] > cfg.min_overlap) & active & ~assigned
            j = np.argmax(np.where(cand, c["score"], -np.inf), axis=1)
            found = cand.any(axis=1) & (c["ign_gt"][:, g] != -1)
            tp = found & (c["ign_gt"][:, g] == 0) & (c["ign_det"][bidx, j] == 0)
            tp_scores.append(c["score"][bidx[tp], j[tp]])
            assigned[bidx[found], j[found]] = True
    thresholds = sample_thresholds(np.concatenate(tp_scores) if tp_scores else np.zeros(0), n_gt)
    n_thr = thresholds.size
    precision = np.zeros(N_SAMPLE_PTS)
    aos = np.zeros(N_SAMPLE_PTS) if want_aos else None
    if n_thr == 0:
        return precision, aos

    # Pass 2: per threshold, largest-overlap matching; counts summed over frames.
    tp = np.zeros(n_thr, dtype=np.int64)
    assigned_counted = np.zeros(n_thr, dtype=np.int64)  # assigned valid dets outside DontCare
    similarity = np.zeros(n_thr)
    for rows in _chunks(size_d, size_g, n_thr):
        c = padded(rows)
        b = rows.size
        elig = (c["ign_det"] != -1)[:, None, :] & (c["score"][:, None, :] >= thresholds[None, :, None])
        valid_det = (c["ign_det"] == 0)[:, None, :]
        short_det = (c["ign_det"] == 1)[:, None, :]
        assigned = np.zeros(elig.shape, dtype=bool)
        bidx = np.arange(b)[:, None]
        for g in range(c["ign_gt"].shape[1]):
            ov_g = c["ov"][:, None, :, g]
            cand = elig & ~assigned & (ov_g > cfg.min_overlap)
            vc = cand & valid_det
            has_v = vc.any(axis=2)
            jv = np.argmax(np.where(vc, ov_g, -1.0), axis=2)
            ic = cand & short_det
            ji = np.argmax(ic, axis=2)
            j = np.where(has_v, jv, ji)
            found = (has_v | ic.any(axis=2)) & (c["ign_gt"][:, g] != -1)[:, None]
            is_tp = found & has_v & (c["ign_gt"][:, g] == 0)[:, None]
            tp += is_tp.sum(axis=0)
            if want_aos:
                delta = c["gt_alpha"][:, g][:, None] - c["det_alpha"][bidx, j]
                similarity += np.where(is_tp, (1.0 + np.cos(delta)) / 2.0, 0.0).sum(axis=0)
            fb, ft = np.nonzero(found)
            assigned[fb, ft, j[fb, ft]] = True
        assigned_counted += (assigned & valid_det & ~c["dc"][:, None, :]).sum(axis=(0, 2))
    # All valid, non-DontCare detections above each threshold, minus those matched.
    base_scores = np.sort(dets.score[(ign_det == 0) & ~dc_hit])
    above = base_scores.size - np.searchsorted(base_scores, thresholds, side="left")
    fp = above - assigned_counted
    denom = tp + fp
    prec = np.where(denom > 0, tp / np.maximum(denom, 1), 0.0)
    precision[:n_thr] = prec
    if aos is not None:
        aos[:n_thr] = np.where(denom > 0, similarity / np.maximum(denom, 1), 0.0)
        aos = interpolate_precision(aos)
    return interpolate_precision(precision), aos


def _ignore_flags(objs: _Objects, spec: ClassSpec, difficulty: int, is_gt: bool) -> np.ndarray:
    cls = spec.name.lower()
    if is_gt:
        valid = np.where(objs.type_lower == cls, 1,
                         np.where(objs.type_lower == (spec.neighbour or "").lower(), 0, -1))
        height = objs.bbox[:, 3] - objs.bbox[:, 1]
        # The devkit drops ground truth with height < min (the Python port: <=).
        out_of_level = ((objs.occluded > MAX_OCCLUSION[difficulty])
                        | (objs.truncated > MAX_TRUNCATION[difficulty])
                        | (height < MIN_HEIGHT_PX[difficulty]))
        return np.where((valid == 1) & ~out_of_level, 0,
                        np.where((valid == 0) | ((valid == 1) & out_of_level), 1, -1)).astype(np.int64)
    # Detections: the devkit truncates the height to an integer; short detections of any class
    # are "ignored" (they may absorb a ground truth), others of another class are not evaluated.
    height = np.trunc(np.abs(objs.bbox[:, 1] - objs.bbox[:, 3]))
    return np.where(height < MIN_HEIGHT_PX[difficulty], 1,
                    np.where(objs.type_lower == cls, 0, -1)).astype(np.int64)


# --- public API --------------------------------------------------------------------------------
def evaluate(gt_frames: Sequence[Sequence[KittiObject]], pred_frames: Sequence[Sequence[KittiObject]], *,
             classes: Iterable[str] = ("Car",),
             pred_right_boxes: Sequence[np.ndarray | None] | None = None,
             gt_right_boxes: Sequence[np.ndarray] | None = None,
             calibs: Sequence[Any] | None = None,
             image_sizes: Sequence[tuple[int, int] | None] | None = None,
             progress: bool = False) -> dict:
    """KITTI metrics of per-frame predictions against per-frame labels, in memory.

    gt_frames[f]: the label objects of frame f (all classes, DontCare included).
    pred_frames[f]: the detections of frame f, each with a ``score``.
    pred_right_boxes[f]: (len(pred_frames[f]), 4) right-image boxes x1 y1 x2 y2, or None (frame
    without right boxes). Stereo AP is computed only when every frame with detections has them.
    gt_right_boxes[f]: (len(gt_frames[f]), 4) right boxes of the labels; if not given they are
    projected from ``calibs[f]`` (a KittiCalib, a RectifiedStereo or P3 as a (3, 4) array) and
    clipped to ``image_sizes[f]`` = (W, H) (None: not clipped).
    Returns ``{class: {"R40": {key: [easy, moderate, hard]}, "R11": {...}}}`` (the layout of
    docs/EVALUATION.md, percent). ``aos`` is None when a detection has alpha = -10 (the devkit then skips AOS),
    ``stereo2d@...`` None when there are no right boxes.
    """
    classes = list(classes)
    for name in classes:
        if name not in CLASS_SPECS:
            raise GeometryError(f"cannot evaluate class {name!r}; known: {sorted(CLASS_SPECS)}")
    n_frames = len(gt_frames)
    if len(pred_frames) != n_frames:
        raise GeometryError(f"{n_frames} ground-truth frames but {len(pred_frames)} prediction frames")
    for f, objs in enumerate(pred_frames):
        for o in objs:
            if o.score is None:
                raise GeometryError(f"frame {f}: detection without a score ({o.type})")

    stereo = False
    if pred_right_boxes is not None:
        if len(pred_right_boxes) != n_frames:
            raise GeometryError(f"pred_right_boxes has {len(pred_right_boxes)} frames, expected {n_frames}")
        stereo = all(pred_right_boxes[f] is not None for f in range(n_frames) if len(pred_frames[f]))
    if stereo:
        for f in range(n_frames):
            rb = pred_right_boxes[f]
            if rb is not None and np.asarray(rb).reshape(-1, 4).shape[0] != len(pred_frames[f]):
                raise GeometryError(f"frame {f}: {np.asarray(rb).reshape(-1, 4).shape[0]} right boxes "
                                    f"for {len(pred_frames[f])} detections")
        if gt_right_boxes is None:
            if calibs is None:
                raise GeometryError("stereo AP needs gt_right_boxes or calibs (P3) to project the labels")
            sizes = image_sizes if image_sizes is not None else [None] * n_frames
            gt_right_boxes = [right_boxes_from_labels(list(gt_frames[f]), _p3_of(calibs[f]), sizes[f])
                              if len(pred_frames[f]) else np.zeros((len(gt_frames[f]), 4))
                              for f in range(n_frames)]
        if len(gt_right_boxes) != n_frames:
            raise GeometryError(f"gt_right_boxes has {len(gt_right_boxes)} frames, expected {n_frames}")
        for f in range(n_frames):
            rows = np.asarray(gt_right_boxes[f], dtype=np.float64).reshape(-1, 4).shape[0]
            if rows != len(gt_frames[f]):
                raise GeometryError(f"frame {f}: {rows} ground-truth right boxes for {len(gt_frames[f])} labels")
        pred_right = [np.zeros((0, 4)) if rb is None else rb for rb in pred_right_boxes]
    else:
        pred_right = None

    not_dc = lambda o: o.type != "DontCare"  # noqa: E731
    gts = _Objects.stack(gt_frames, not_dc, gt_right_boxes if stereo else None)
    dcs = _Objects.stack(gt_frames, lambda o: o.type == "DontCare", None)
    dets = _Objects.stack(pred_frames, lambda o: True, pred_right)
    compute_aos = not bool(np.any(dets.alpha == _INVALID_ALPHA))

    overlaps, dc_overlaps, pa, pb = _pair_overlaps(gts, dcs, dets, stereo, progress)

    results: dict = {}
    specs = [CLASS_SPECS[name] for name in classes]
    configs_per_class = {spec.name: _configs(spec, stereo) for spec in specs}
    total = sum(len(c) for c in configs_per_class.values()) * len(DIFFICULTIES)
    bar = tqdm(total=total, desc="evaluate", unit="metric", disable=not progress, leave=False)
    for spec in specs:
        per_sampling: dict[str, dict[str, list | None]] = {
            s: {k: [0.0, 0.0, 0.0] for k in metric_keys(spec)} for s in ("R40", "R11")}
        if not compute_aos:
            for s in per_sampling:
                per_sampling[s]["aos"] = None
        if not stereo:
            for s in per_sampling:
                per_sampling[s][metric_keys(spec)[-1]] = None
        for d in range(len(DIFFICULTIES)):
            ign_gt = _ignore_flags(gts, spec, d, True)
            ign_det = _ignore_flags(dets, spec, d, False)
            n_gt = int(np.sum(ign_gt == 0))
            for cfg in configs_per_class[spec.name]:
                dc_hit = _dc_hits(dc_overlaps[cfg.overlap], dets, cfg.min_overlap)
                prec, aos = _precision_curves(cfg, overlaps[cfg.overlap], pa, pb, dc_hit, ign_gt, ign_det,
                                              gts, dets, n_gt, compute_aos)
                for s in ("R40", "R11"):
                    per_sampling[s][cfg.key][d] = average_precision(prec, s)
                    if aos is not None:
                        per_sampling[s]["aos"][d] = average_precision(aos, s)
                bar.update(1)
        results[spec.name] = per_sampling
    bar.close()
    return results


def _configs(spec: ClassSpec, stereo: bool) -> list[_Config]:
    keys = metric_keys(spec)
    cfgs = [_Config(keys[0], "2d", spec.overlap_2d, True),
            _Config(keys[2], "bev", spec.overlap_3d_strict, False),
            _Config(keys[3], "bev", spec.overlap_3d_loose, False),
            _Config(keys[4], "3d", spec.overlap_3d_strict, False),
            _Config(keys[5], "3d", spec.overlap_3d_loose, False)]
    if stereo:
        cfgs.append(_Config(keys[6], "stereo", spec.overlap_2d, False))
    return cfgs


def _pair_overlaps(gts: _Objects, dcs: _Objects, dets: _Objects, stereo: bool, progress: bool):
    """Overlaps of every within-frame (detection, ground truth) and (detection, DontCare) pair."""
    pa, pb, pair_off = _frame_pairs(dets.offsets, gts.offsets)
    qa, qb, dc_off = _frame_pairs(dets.offsets, dcs.offsets)
    kinds = ("2d", "bev", "3d") + (("stereo",) if stereo else ())
    overlaps = {k: np.zeros(pa.size) for k in kinds}
    dc_overlaps = {k: np.zeros(qa.size) for k in kinds}
    det_bev, gt_bev, dc_bev = (bev_from_box3d(o.box3d) for o in (dets, gts, dcs))
    n_frames = len(gts.offsets) - 1
    with tqdm(total=n_frames, desc="overlaps", unit="frame", disable=not progress, leave=False) as bar:
        for f0 in range(0, n_frames, _PAIR_FRAME_CHUNK):
            f1 = min(f0 + _PAIR_FRAME_CHUNK, n_frames)
            s = slice(pair_off[f0], pair_off[f1])
            i, j = pa[s], pb[s]
            overlaps["2d"][s] = iou2d_pairs(dets.bbox[i], gts.bbox[j])
            overlaps["bev"][s] = bev_iou_pairs(det_bev[i], gt_bev[j])
            overlaps["3d"][s] = iou3d_pairs(dets.box3d[i], gts.box3d[j])
            if stereo:
                overlaps["stereo"][s] = np.minimum(overlaps["2d"][s], iou2d_pairs(dets.right[i], gts.right[j]))
            t = slice(dc_off[f0], dc_off[f1])
            i, j = qa[t], qb[t]
            # criterion 0: the share of the detection inside the DontCare region. The devkit uses
            # the metric's own overlap; KITTI's DontCare rows carry a placeholder 3D box far away,
            # so in BEV/3D nothing is absorbed. Stereo uses the left box (no right DontCare box).
            dc_overlaps["2d"][t] = iou2d_pairs(dets.bbox[i], dcs.bbox[j], 0)
            dc_overlaps["bev"][t] = bev_iou_pairs(det_bev[i], dc_bev[j], 0)
            dc_overlaps["3d"][t] = iou3d_pairs(dets.box3d[i], dcs.box3d[j], 0)
            if stereo:
                dc_overlaps["stereo"][t] = dc_overlaps["2d"][t]
            bar.update(f1 - f0)
    return overlaps, {k: (v, qa) for k, v in dc_overlaps.items()}, pa, pb


def _dc_hits(dc_pair: tuple[np.ndarray, np.ndarray], dets: _Objects, min_overlap: float) -> np.ndarray:
    """(Nd,) bool: the detection overlaps some DontCare region by more than ``min_overlap``."""
    values, det_rows = dc_pair
    hit = np.zeros(len(dets), dtype=bool)
    hit[det_rows[values > min_overlap]] = True
    return hit


# --- folders -----------------------------------------------------------------------------------
def png_size(path: str | Path) -> tuple[int, int]:
    """(W, H) of an image file, from the PNG header (no decoding); other formats are decoded."""
    path = Path(path)
    try:
        with open(path, "rb") as fh:
            head = fh.read(24)
    except OSError as exc:
        raise DatasetError(f"cannot read image {path}: {exc}") from None
    if head[:8] == b"\x89PNG\r\n\x1a\n" and head[12:16] == b"IHDR":
        return int.from_bytes(head[16:20], "big"), int.from_bytes(head[20:24], "big")
    import cv2

    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise DatasetError(f"cannot decode image {path}")
    return int(img.shape[1]), int(img.shape[0])


def read_prediction_records(path: str | Path) -> list[dict]:
    """The records of a ``predict`` JSON file: a list of objects or ``{"objects": [...]}``."""
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise KittiFormatError(str(path), None, f"not a readable JSON file ({exc})") from None
    if isinstance(data, dict):
        data = data.get("objects")
    if not isinstance(data, list) or not all(isinstance(r, dict) for r in data):
        raise KittiFormatError(str(path), None, 'expected a list of objects or {"objects": [...]}')
    return data


def _right_boxes_of_records(records: list[dict], path: Path) -> np.ndarray | None:
    """(N, 4) right boxes of the records, or None when a record has no ``box_right``."""
    if any("box_right" not in r for r in records):
        return None
    if not records:
        return np.zeros((0, 4), dtype=np.float64)
    try:
        boxes = np.array([[float(v) for v in r["box_right"]] for r in records], dtype=np.float64)
    except (TypeError, ValueError):
        raise KittiFormatError(str(path), None, "box_right must be 4 numbers") from None
    boxes = boxes.reshape(len(records), -1)
    if boxes.shape[1] != 4 or not np.all(np.isfinite(boxes)):
        raise KittiFormatError(str(path), None, "box_right must be 4 finite numbers")
    return boxes


def load_predictions(pred_dir: str | Path, frame_ids: Sequence[str], progress: bool = False
                     ) -> tuple[list[list[KittiObject]], list[np.ndarray | None]]:
    """Read ``predict`` output: per frame the result lines of NNNNNN.txt (missing file: no
    detections) and the right boxes of NNNNNN.json (None when absent or without ``box_right``)."""
    pred_dir = Path(pred_dir)
    if not pred_dir.is_dir():
        raise DatasetError(f"{pred_dir}: prediction folder not found")
    frames: list[list[KittiObject]] = []
    rights: list[np.ndarray | None] = []
    for fid in tqdm(frame_ids, desc="predictions", unit="frame", disable=not progress, leave=False):
        txt, js = pred_dir / f"{fid}.txt", pred_dir / f"{fid}.json"
        objs = read_labels(txt) if txt.is_file() else []
        for lineno, o in enumerate(objs, start=1):
            if o.score is None:
                raise KittiFormatError(str(txt), lineno, "result lines need 16 fields (a score)")
        right = None
        if js.is_file():
            records = read_prediction_records(js)
            if len(records) != len(objs):
                raise KittiFormatError(str(js), None, f"{len(records)} records but {len(objs)} lines in {txt.name}")
            right = _right_boxes_of_records(records, js)
        frames.append(objs)
        rights.append(right)
    return frames, rights


def evaluate_folders(gt_root: str | Path, pred_dir: str | Path, split: str | Path | None = None,
                     classes: Iterable[str] = ("Car",), progress: bool = False) -> dict:
    """KITTI metrics of a ``predict`` output folder against a KITTI-layout label folder.

    gt_root: dataset root (``training/label_2``, ``training/calib``, ``training/image_3``, ...).
    pred_dir: folder with NNNNNN.txt result files (16 fields; empty or missing = no detections)
    and optionally NNNNNN.json records carrying ``box_right`` (enables stereo AP).
    split: a name under ImageSets (``val``), a list file, or None for every frame in image_2.
    Returns the ``--json`` layout of :func:`evaluate`.
    """
    folder = KittiFolder(gt_root)
    if not folder.has_labels():
        raise DatasetError(f"{gt_root}: no training/label_2 folder (ground truth needed)")
    ids = folder.split_ids(split)
    if not ids:
        raise DatasetError(f"{gt_root}: the split has no frames")
    preds, rights = load_predictions(pred_dir, ids, progress)
    gt_frames = [folder.labels(fid) for fid in tqdm(ids, desc="labels", unit="frame",
                                                     disable=not progress, leave=False)]
    stereo = all(rights[f] is not None for f in range(len(ids)) if preds[f])
    gt_right = None
    if stereo:
        gt_right = []
        for f, fid in enumerate(tqdm(ids, desc="right boxes", unit="frame", disable=not progress, leave=False)):
            if not preds[f]:
                gt_right.append(np.zeros((len(gt_frames[f]), 4)))
                continue
            image = folder.dir / "image_3" / f"{fid}.png"
            if not image.is_file():
                image = folder.dir / "image_2" / f"{fid}.png"
            if not image.is_file():
                raise DatasetError(f"missing file {folder.dir / 'image_3' / f'{fid}.png'} (right image size)")
            gt_right.append(right_boxes_from_labels(gt_frames[f], folder.calib(fid).P3, png_size(image)))
    return evaluate(gt_frames, preds, classes=classes, pred_right_boxes=rights if stereo else None,
                    gt_right_boxes=gt_right, progress=progress)


# --- report ------------------------------------------------------------------------------------
def _table_groups(spec: ClassSpec) -> list[tuple[str, list[str]]]:
    k = metric_keys(spec)
    # Paper table 1 (2D: left, stereo; plus AOS) and table 2 (BEV/3D at the loose and strict IoU).
    return [("2D detection", [k[0], k[6], k[1]]), ("bird's eye view and 3D", [k[3], k[2], k[5], k[4]])]


def format_table(results: dict) -> str:
    """Text tables laid out like the paper's: Easy/Moderate/Hard columns under each metric, one
    row per sampling (R40, R11), one pair of tables per class. Unavailable metrics show ``-``."""
    lines: list[str] = []
    for cls, per_sampling in results.items():
        for title, keys in _table_groups(CLASS_SPECS[cls]):
            head1 = f"{cls:<8}" + "".join(f"| {_label(k):^24}" for k in keys)
            head2 = f"{'':<8}" + "".join(f"| {'Easy':>8}{'Mode':>8}{'Hard':>8}" for _ in keys)
            lines += [f"{cls}: {title}", head1, head2, "-" * len(head2)]
            for sampling in ("R40", "R11"):
                row = f"{sampling:<8}"
                for k in keys:
                    vals = per_sampling[sampling].get(k)
                    cells = [f"{v:>8.2f}" for v in vals] if vals is not None else [f"{'-':>8}"] * 3
                    row += "| " + "".join(cells)
                lines.append(row)
            lines.append("")
    return "\n".join(lines).rstrip() + "\n"


def _label(key: str) -> str:
    if key == "aos":
        return "AOS"
    name, _, thr = key.partition("@")
    return {"2d": "AP_2d", "bev": "AP_bv", "3d": "AP_3d", "stereo2d": "AP_2d stereo"}[name] + f" (IoU={thr})"
