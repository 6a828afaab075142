"""Fitting the depth intervals (:class:`geometry.pipeline.depth_interval.DepthIntervalModel`) on
labelled frames, and measuring how often they hold.

Each matched box (3D IoU > 0 with a labelled car, as the confidence fit matches) contributes its
signed disparity error ``(z_true - z) * f * b / z**2``; per distance bucket and 3D-confidence band
the interval keeps its ``(1 - coverage) / 2`` and ``(1 + coverage) / 2`` quantiles. A cell with
fewer than :data:`MIN_CELL` boxes takes its bucket's quantiles over all bands (and a bucket with
fewer, all boxes'): a quantile of a handful of boxes is noise.
"""

from __future__ import annotations

import numpy as np

from geometry.pipeline.depth_interval import (CONFIDENCE_EDGES, COVERAGE, DEPTH_EDGES_M, DepthIntervalModel,
                                              confidence_band, depth_bucket)

MIN_CELL = 40


def _quantiles(err: np.ndarray, coverage: float) -> tuple[float, float]:
    lo, hi = np.quantile(err, [(1 - coverage) / 2, (1 + coverage) / 2])
    return float(lo), float(hi)


def fit_depth_intervals(z: np.ndarray, z_true: np.ndarray, score_3d: np.ndarray | None, fb: np.ndarray,
                        coverage: float = COVERAGE) -> DepthIntervalModel:
    """The model of boxes at depths ``z`` (N,) whose cars are at ``z_true`` (N,), with 3D confidences
    ``score_3d`` (N,) or None, seen by rigs of ``fb`` = focal x baseline (N,) pixel-metres."""
    z, z_true, fb = (np.asarray(a, np.float64) for a in (z, z_true, fb))
    if not (z.shape == z_true.shape == fb.shape) or z.ndim != 1:
        raise ValueError("z, z_true and fb must be equal (N,) arrays")
    if z.size < MIN_CELL:
        raise ValueError(f"{z.size} matched boxes: the depth intervals need at least {MIN_CELL}")
    err = (z_true - z) * fb / z ** 2
    bucket, band = depth_bucket(z), confidence_band(score_3d, z.size)
    overall = _quantiles(err, coverage)
    rows, counts = [], []
    for b in range(len(DEPTH_EDGES_M) + 1):
        in_bucket = bucket == b
        bucket_q = _quantiles(err[in_bucket], coverage) if in_bucket.sum() >= MIN_CELL else overall
        row, row_counts = [], []
        for c in range(len(CONFIDENCE_EDGES) + 1):
            cell = in_bucket & (band == c)
            row.append(_quantiles(err[cell], coverage) if cell.sum() >= MIN_CELL else bucket_q)
            row_counts.append(int(cell.sum()))
        rows.append(tuple(row))
        counts.append(row_counts)
    return DepthIntervalModel(tuple(rows), coverage, {"boxes": int(z.size), "cell_counts": counts})


def coverage_by_bucket(intervals: np.ndarray, z_true: np.ndarray, z: np.ndarray) -> list[dict]:
    """Per distance bucket of ``z``: boxes, the share of ``z_true`` inside ``intervals`` (N, 2) and
    the median width (metres)."""
    intervals, z_true, z = (np.asarray(a, np.float64) for a in (intervals, z_true, z))
    inside = (z_true >= intervals[:, 0]) & (z_true <= intervals[:, 1])
    width = intervals[:, 1] - intervals[:, 0]
    bucket = depth_bucket(z)
    names = [f"{lo:g}-{hi:g} m" for lo, hi in zip((0.0,) + DEPTH_EDGES_M, DEPTH_EDGES_M)] + [f"{DEPTH_EDGES_M[-1]:g}+ m"]
    out = []
    for b, name in enumerate(names):
        sel = bucket == b
        out.append({"bucket": name, "boxes": int(sel.sum()),
                    "coverage": float(inside[sel].mean()) if sel.any() else None,
                    "median_width_m": float(np.median(width[sel])) if sel.any() else None})
    return out
