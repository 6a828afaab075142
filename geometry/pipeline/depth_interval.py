"""A 90 % interval for the depth of each aligned 3D box.

A stereo depth ``z`` from a disparity error of ``e`` pixels is off by about ``e * z**2 / (f * b)``
(``f`` the focal length in pixels, ``b`` the baseline in metres): the error in depth grows with
the square of the distance and shrinks with the rig's ``f * b``. The pixels that count are the
network's: every camera is resized to the same focal length before the network
(:func:`geometry.pipeline.input_policy.camera_scale`), and the boxes, keypoints and alignment grids
that fix the depth are as coarse as that input whatever the camera's own resolution, so ``f`` is
the focal length of the network input (:func:`network_fb`). :class:`DepthIntervalModel` keeps,
per distance bucket and per 3D-confidence band, the 5 % and 95 % quantiles of the signed disparity
error ``(z_true - z) * f * b / z**2`` of matched boxes on fitting frames (fitted by
:func:`geometry.eval.depth_interval_fit.fit_depth_intervals`); an object's interval is then
``z + q * z**2 / (f * b)`` for the two quantiles ``q`` of its bucket and band. The model travels in
the ONNX metadata (``stereo_rcnn.depth_interval``), like the 3D confidence: it describes one
network's errors.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass

import numpy as np

from geometry.calib import RectifiedStereo
from geometry.detections import metadata_key

META_KEY = metadata_key("depth_interval")
# upper edges of the distance buckets (metres): 0-20, 20-40, 40+
DEPTH_EDGES_M = (20.0, 40.0)
# upper edges of the 3D-confidence bands (the last band is everything above)
CONFIDENCE_EDGES = (0.3, 0.7)
COVERAGE = 0.9


def depth_bucket(z: np.ndarray) -> np.ndarray:
    """(N,) int: the distance bucket of each depth (0: < 20 m, 1: 20-40 m, 2: >= 40 m)."""
    return np.searchsorted(np.asarray(DEPTH_EDGES_M), np.asarray(z, np.float64), side="right")


def confidence_band(score_3d: np.ndarray | None, n: int) -> np.ndarray:
    """(N,) int: the 3D-confidence band of each box (all in band 0 without a confidence)."""
    if score_3d is None:
        return np.zeros(n, dtype=np.int64)
    return np.searchsorted(np.asarray(CONFIDENCE_EDGES), np.nan_to_num(np.asarray(score_3d, np.float64)), side="right")


# what the quantiles are measured in: pixels of disparity at the network input's focal length
BASIS = "network_input_px"


def network_fb(stereo: RectifiedStereo, resize_factor: float) -> float:
    """The focal length x baseline (pixel-metres) of a rig as the network sees it, its images resized
    by ``resize_factor``."""
    return float(stereo.fx * resize_factor * stereo.baseline_m)


def depth_scale(z: np.ndarray, fb: float | np.ndarray) -> np.ndarray:
    """(N,) metres of depth per pixel of disparity at depth ``z``: ``z**2 / (f * b)``."""
    return np.asarray(z, np.float64) ** 2 / fb


@dataclass(frozen=True)
class DepthIntervalModel:
    """``quantiles[bucket][band] = (lo, hi)``: the disparity-error quantiles (pixels) of each cell;
    ``fitted_on``: what it was fitted on, with each cell's sample count."""

    quantiles: tuple[tuple[tuple[float, float], ...], ...]
    coverage: float = COVERAGE
    fitted_on: dict | None = None

    def __post_init__(self) -> None:
        shape = (len(DEPTH_EDGES_M) + 1, len(CONFIDENCE_EDGES) + 1)
        if len(self.quantiles) != shape[0] or any(len(row) != shape[1] for row in self.quantiles):
            raise ValueError(f"depth interval quantiles must be {shape[0]} buckets x {shape[1]} bands")
        for row in self.quantiles:
            for lo, hi in row:
                if not (math.isfinite(lo) and math.isfinite(hi) and lo <= hi):
                    raise ValueError(f"depth interval quantiles must be finite with lo <= hi, got ({lo}, {hi})")

    def interval(self, z: np.ndarray, score_3d: np.ndarray | None, fb: float) -> np.ndarray:
        """(N, 2) [lo, hi] metres for depths ``z`` (N,) with 3D confidences ``score_3d``, seen by a rig
        of ``fb`` (:func:`network_fb`)."""
        z = np.asarray(z, np.float64)
        q = np.asarray(self.quantiles, np.float64)[depth_bucket(z), confidence_band(score_3d, z.size)]  # (N, 2)
        lo_hi = z[:, None] + q * depth_scale(z, fb)[:, None]
        return np.maximum(lo_hi, 0.0)

    def to_json(self) -> str:
        return json.dumps({"basis": BASIS, "depth_edges_m": list(DEPTH_EDGES_M), "confidence_edges": list(CONFIDENCE_EDGES),
                           "coverage": self.coverage, "quantiles": [[list(c) for c in row] for row in self.quantiles],
                           "fitted_on": self.fitted_on or {}})

    @classmethod
    def from_json(cls, text: str) -> "DepthIntervalModel":
        """Parse :meth:`to_json`'s text; ``ValueError`` names what is wrong."""
        try:
            doc = json.loads(text)
        except json.JSONDecodeError as exc:
            raise ValueError(f"depth interval model is not JSON: {exc}") from None
        if not isinstance(doc, dict):
            raise ValueError("depth interval model must be a JSON object")
        if (doc.get("basis") != BASIS or doc.get("depth_edges_m") != list(DEPTH_EDGES_M)
                or doc.get("confidence_edges") != list(CONFIDENCE_EDGES)):
            raise ValueError("depth interval model has another basis or other buckets than this version (fit it again)")
        try:
            quantiles = tuple(tuple((float(c[0]), float(c[1])) for c in row) for row in doc["quantiles"])
            coverage = float(doc.get("coverage", COVERAGE))
        except (KeyError, TypeError, ValueError, IndexError) as exc:
            raise ValueError(f"depth interval quantiles are malformed: {exc}") from None
        fitted_on = doc.get("fitted_on")
        return cls(quantiles, coverage, fitted_on if isinstance(fitted_on, dict) else None)
