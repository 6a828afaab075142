"""What the KITTI metrics are: classes, difficulties, metric keys, and AP from a precision curve.

The parameters and the arithmetic of the official devkit (``cpp/evaluate_object.cpp``): per class
the IoU thresholds and the neighbouring class that is ignored, per difficulty the minimum height
and the maximum occlusion and truncation, the 41 recall steps and the R11/R40 averages. All
numbers are percentages. The matching that produces the curves is :mod:`geometry.eval.kitti_matching`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from geometry.shapes import check_shape

DIFFICULTIES = ("easy", "moderate", "hard")
MIN_HEIGHT_PX = (40, 25, 25)
MAX_OCCLUSION = (0, 1, 2)
MAX_TRUNCATION = (0.15, 0.3, 0.5)
N_SAMPLE_PTS = 41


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
