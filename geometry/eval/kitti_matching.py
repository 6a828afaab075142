"""The devkit's matching of detections to ground truth, vectorised: precision and AOS curves.

Per class and difficulty, every ground-truth object is *valid* (counts for recall), *ignored*
(a neighbouring class such as Van for Car, or outside the difficulty: it may absorb a detection,
which is then neither TP nor FP) or *not evaluated* (other classes). Detections whose 2D height
is under the difficulty's minimum are ignored too (:func:`ignore_flags`). The devkit's two passes
are reproduced (:func:`precision_curves`):

1. match greedily, ground truth in file order, each taking the highest-scoring free detection
   with overlap > threshold; the scores of the true positives give 41 score thresholds, one per
   1/40 of recall (:func:`geometry.eval.kitti_metrics.sample_thresholds`);
2. for each threshold, drop the detections scoring below it and match again, now each ground
   truth taking the free detection with the *largest overlap* (a non-ignored one before an
   ignored one); unmatched detections inside a DontCare region are not false positives.

Vectorisation: overlaps are computed for all (detection, ground truth) pairs of all frames at
once (:func:`pair_overlaps`); the greedy matching loops over the ground-truth slot of a frame (at
most a few tens) with every frame and every threshold of a chunk processed together as (frames,
thresholds, detections) arrays.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Sequence

import numpy as np
from tqdm import tqdm

from geometry.iou3d import bev_from_box3d, bev_iou_pairs, iou2d_pairs, iou3d_pairs
from geometry.eval.kitti_metrics import (MAX_OCCLUSION, MAX_TRUNCATION, MIN_HEIGHT_PX, N_SAMPLE_PTS, ClassSpec,
                                         interpolate_precision, sample_thresholds)
from geometry.kitti.labels import KittiObject, labels_to_arrays

# Upper bound on (frames x thresholds x detections) elements per matching chunk.
_CHUNK_ELEMENTS = 1 << 20
_PAIR_FRAME_CHUNK = 512


@dataclass
class ObjectArrays:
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
              right: Sequence[np.ndarray] | None) -> "ObjectArrays":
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


@dataclass
class MatchConfig:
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


class _CandidateFrames:
    """The frames of one metric's greedy loop, as rows of dense per-frame arrays.

    Only ground truth with a candidate (a pair with overlap > threshold) and detections with a
    candidate take part in the loop; the rest contribute constants (valid GT without candidate: a
    FN; detection without candidate: a FP unless ignored or in DontCare). :meth:`padded` builds the
    dense (B, D, G) arrays of a chunk of frames only when that chunk is matched.
    """

    def __init__(self, ok: np.ndarray, ov: np.ndarray, pa: np.ndarray, pb: np.ndarray, dc_hit: np.ndarray,
                 ign_gt: np.ndarray, ign_det: np.ndarray, gts: ObjectArrays, dets: ObjectArrays) -> None:
        self._ov, self._pa, self._pb, self._dc_hit = ov, pa, pb, dc_hit
        self._ign_gt, self._ign_det, self._gts, self._dets = ign_gt, ign_det, gts, dets
        gt_keep = np.zeros(len(gts), dtype=bool)
        gt_keep[pb[ok]] = True
        det_keep = np.zeros(len(dets), dtype=bool)
        det_keep[pa[ok]] = True
        self._gk, self._dk = gk, dk = np.flatnonzero(gt_keep), np.flatnonzero(det_keep)
        loop_frames = np.unique(gts.frame[gk])
        self._row_of_frame = row_of_frame = np.full(len(gts.offsets) - 1, -1, dtype=np.int64)
        row_of_frame[loop_frames] = np.arange(loop_frames.size)
        self._g_row, g_loc = row_of_frame[gts.frame[gk]], _local_rank(gts.frame[gk])
        self._d_row, d_loc = row_of_frame[dets.frame[dk]], _local_rank(dets.frame[dk])
        self.n_rows = n_rows = loop_frames.size
        self._size_g = np.bincount(self._g_row, minlength=n_rows)
        self._size_d = np.bincount(self._d_row, minlength=n_rows)
        self._gt_local = np.full(len(gts), -1, dtype=np.int64)
        self._gt_local[gk] = g_loc
        self._det_local = np.full(len(dets), -1, dtype=np.int64)
        self._det_local[dk] = d_loc
        self._okp = okp = np.flatnonzero(ok)
        self._p_row = row_of_frame[dets.frame[pa[okp]]]

    def chunks(self, depth: int) -> list[np.ndarray]:
        """The loop frames in chunks of at most _CHUNK_ELEMENTS (frames x ``depth`` x detections)."""
        return _chunks(self._size_d, self._size_g, depth) if self.n_rows else []

    def padded(self, rows: np.ndarray) -> dict[str, np.ndarray]:
        """Dense (B, D, G) overlaps and per-slot attributes of the frames ``rows``."""
        gts, dets, row_of_frame = self._gts, self._dets, self._row_of_frame
        pa, pb = self._pa, self._pb
        b = rows.size
        dmax, gmax = int(self._size_d[rows].max()), int(self._size_g[rows].max())
        pos = np.full(self.n_rows, -1, dtype=np.int64)
        pos[rows] = np.arange(b)
        out = {
            "ov": np.zeros((b, dmax, gmax)), "ign_gt": np.full((b, gmax), -1, dtype=np.int64),
            "gt_alpha": np.zeros((b, gmax)), "ign_det": np.full((b, dmax), -1, dtype=np.int64),
            "score": np.full((b, dmax), -np.inf), "det_alpha": np.zeros((b, dmax)),
            "dc": np.zeros((b, dmax), dtype=bool),
        }
        sel = self._okp[pos[self._p_row] >= 0]
        out["ov"][pos[row_of_frame[dets.frame[pa[sel]]]], self._det_local[pa[sel]],
                  self._gt_local[pb[sel]]] = self._ov[sel]
        gs = self._gk[pos[self._g_row] >= 0]
        gr, gl = pos[row_of_frame[gts.frame[gs]]], self._gt_local[gs]
        out["ign_gt"][gr, gl] = self._ign_gt[gs]
        out["gt_alpha"][gr, gl] = gts.alpha[gs]
        ds = self._dk[pos[self._d_row] >= 0]
        dr, dl = pos[row_of_frame[dets.frame[ds]]], self._det_local[ds]
        out["ign_det"][dr, dl] = self._ign_det[ds]
        out["score"][dr, dl] = dets.score[ds]
        out["det_alpha"][dr, dl] = dets.alpha[ds]
        out["dc"][dr, dl] = self._dc_hit[ds]
        return out


def _true_positive_scores(frames: _CandidateFrames, min_overlap: float) -> np.ndarray:
    """Pass 1: scores of the true positives (each ground truth takes its highest-scoring candidate)."""
    tp_scores: list[np.ndarray] = []
    for rows in frames.chunks(1):
        c = frames.padded(rows)
        b = rows.size
        assigned = np.zeros(c["ign_det"].shape, dtype=bool)
        active = c["ign_det"] != -1
        bidx = np.arange(b)
        for g in range(c["ign_gt"].shape[1]):
            cand = (c["ov"][:, :, g] > min_overlap) & active & ~assigned
            j = np.argmax(np.where(cand, c["score"], -np.inf), axis=1)
            found = cand.any(axis=1) & (c["ign_gt"][:, g] != -1)
            tp = found & (c["ign_gt"][:, g] == 0) & (c["ign_det"][bidx, j] == 0)
            tp_scores.append(c["score"][bidx[tp], j[tp]])
            assigned[bidx[found], j[found]] = True
    return np.concatenate(tp_scores) if tp_scores else np.zeros(0)


def _counts_per_threshold(frames: _CandidateFrames, thresholds: np.ndarray, min_overlap: float, want_aos: bool
                          ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Pass 2: per threshold, largest-overlap matching; counts summed over frames.

    Returns (T,) true positives, (T,) assigned valid detections outside DontCare and (T,) summed
    orientation similarity of the true positives (zeros unless ``want_aos``).
    """
    n_thr = thresholds.size
    tp = np.zeros(n_thr, dtype=np.int64)
    assigned_counted = np.zeros(n_thr, dtype=np.int64)
    similarity = np.zeros(n_thr)
    for rows in frames.chunks(n_thr):
        c = frames.padded(rows)
        b = rows.size
        elig = (c["ign_det"] != -1)[:, None, :] & (c["score"][:, None, :] >= thresholds[None, :, None])
        valid_det = (c["ign_det"] == 0)[:, None, :]
        short_det = (c["ign_det"] == 1)[:, None, :]
        assigned = np.zeros(elig.shape, dtype=bool)
        bidx = np.arange(b)[:, None]
        for g in range(c["ign_gt"].shape[1]):
            ov_g = c["ov"][:, None, :, g]
            cand = elig & ~assigned & (ov_g > min_overlap)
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
    return tp, assigned_counted, similarity


def precision_curves(cfg: MatchConfig, ov: np.ndarray, pa: np.ndarray, pb: np.ndarray,
                     dc_hit: np.ndarray, ign_gt: np.ndarray, ign_det: np.ndarray,
                     gts: ObjectArrays, dets: ObjectArrays, n_gt: int, compute_aos: bool
                     ) -> tuple[np.ndarray, np.ndarray | None]:
    """One (class, difficulty, metric, threshold): (41,) interpolated precision and AOS curves.

    ov: (P,) overlaps of the pairs (pa[i] detection row, pb[i] ground-truth row); dc_hit: (Nd,)
    the detection overlaps a DontCare region by more than the threshold; ign_gt (Ng,) and ign_det
    (Nd,) in {0 valid, 1 ignored, -1 not evaluated} (:func:`ignore_flags`); n_gt: valid ground truth.
    """
    want_aos = cfg.aos and compute_aos
    ok = (ov > cfg.min_overlap) & (ign_det[pa] != -1) & (ign_gt[pb] != -1)
    frames = _CandidateFrames(ok, ov, pa, pb, dc_hit, ign_gt, ign_det, gts, dets)
    thresholds = sample_thresholds(_true_positive_scores(frames, cfg.min_overlap), n_gt)
    n_thr = thresholds.size
    precision = np.zeros(N_SAMPLE_PTS)
    aos = np.zeros(N_SAMPLE_PTS) if want_aos else None
    if n_thr == 0:
        return precision, aos
    tp, assigned_counted, similarity = _counts_per_threshold(frames, thresholds, cfg.min_overlap, want_aos)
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


def ignore_flags(objs: ObjectArrays, spec: ClassSpec, difficulty: int, is_gt: bool) -> np.ndarray:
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


def pair_overlaps(gts: ObjectArrays, dcs: ObjectArrays, dets: ObjectArrays, stereo: bool, progress: bool):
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


def dc_hits(dc_pair: tuple[np.ndarray, np.ndarray], dets: ObjectArrays, min_overlap: float) -> np.ndarray:
    """(Nd,) bool: the detection overlaps some DontCare region by more than ``min_overlap``."""
    values, det_rows = dc_pair
    hit = np.zeros(len(dets), dtype=bool)
    hit[det_rows[values > min_overlap]] = True
    return hit
