"""Which solved 3D boxes a result reports as ``objects`` and which as ``uncertain``.

A box is reported in ``objects`` when its detection score is at least ``score``, its 3D
confidence (``score_3d``, :mod:`geometry.pipeline.confidence`) at least ``score_3d``, and no better
box stands on the same ground (:mod:`geometry.pipeline.duplicates`); every other solved box goes to
``uncertain``, so nothing is hidden from a user who asks for it. Without a 3D
confidence (no dense alignment, or a model without a fitted confidence) the 3D threshold cannot
apply: it is skipped and the result says why.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from geometry.detections import Detections
from geometry.pipeline.duplicates import duplicate_rows
from geometry.pipeline.objects3d import Objects3D


@dataclass(frozen=True)
class ReportThresholds:
    """``score``: minimum detection score (None: none); ``score_3d``: minimum 3D confidence (None: none)."""

    score: float | None = None
    score_3d: float | None = None

    def split(self, dets: Detections, objs: Objects3D, skip_reason: str | None = None
              ) -> tuple[np.ndarray, dict[str, Any]]:
        """((N,) bool, True for the rows reported in ``objects``; the result's ``thresholds`` record).

        Without 3D confidences (``objs.score_3d`` None) ``skip_reason`` says why the 3D threshold
        did not apply."""
        score_3d = objs.score_3d
        keep = ~duplicate_rows(dets, objs)
        if self.score is not None:
            keep &= np.asarray(dets.scores) >= self.score
        record: dict[str, Any] = {"score": self.score, "score_3d": self.score_3d, "score_3d_skipped": None}
        if self.score_3d is not None:
            if score_3d is None:
                record["score_3d"] = None
                record["score_3d_skipped"] = skip_reason or "no 3D confidence for these boxes"
            else:
                keep &= np.nan_to_num(np.asarray(score_3d, dtype=np.float64), nan=-1.0) >= self.score_3d
        return keep, record
