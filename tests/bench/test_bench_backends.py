"""The backend benchmarks' object matching: what "the reference's objects are kept" counts."""

from __future__ import annotations

import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np

BENCH = Path(__file__).resolve().parents[2] / "bench"
sys.path.insert(0, str(BENCH))

import bench_backend_accuracy  # noqa: E402
import bench_backends  # noqa: E402


class _D(SimpleNamespace):
    def __len__(self) -> int:
        return len(self.scores)


def dets(boxes, scores, labels) -> _D:
    return _D(boxes_left=np.array(boxes, dtype=float).reshape(-1, 4), scores=np.array(scores, dtype=float),
              labels=np.array(labels))


def test_object_match_counts_confident_reference_objects_at_iou_09_same_label() -> None:
    ref = dets([[0, 0, 10, 10], [20, 0, 30, 10], [40, 0, 50, 10]], [0.9, 0.8, 0.3], [0, 0, 0])
    # first kept (IoU 0.95), second moved (IoU 0.67), third below the score floor
    other = dets([[0, 0, 10, 9.5], [22, 0, 32, 10]], [0.9, 0.8], [0, 0])
    assert bench_backend_accuracy.object_match(ref, other) == (2, 1)
    relabelled = dets([[0, 0, 10, 10]], [0.9], [1])
    assert bench_backend_accuracy.object_match(ref, relabelled) == (2, 0)
    assert bench_backend_accuracy.object_match(ref, dets([], [], [])) == (2, 0)


def test_matched_on_response_documents() -> None:
    ref = [{"score": 0.9, "class": "Car", "box_left": [0, 0, 10, 10]},
           {"score": 0.4, "class": "Car", "box_left": [20, 0, 30, 10]}]
    assert bench_backends.matched(ref, [{"score": 0.6, "class": "Car", "box_left": [0, 0, 10, 10]}]) == (1, 1)
    assert bench_backends.matched(ref, [{"score": 0.6, "class": "Van", "box_left": [0, 0, 10, 10]}]) == (1, 0)
    assert bench_backends.matched(ref, []) == (1, 0)
