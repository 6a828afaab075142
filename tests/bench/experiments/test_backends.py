"""The backend benchmarks' object matching: what "the reference's objects are kept" counts."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np

from bench.experiments import bench_backend_accuracy, bench_backends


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


def test_efficiency_is_not_set_against_an_emulated_low_precision_peak() -> None:
    results = {"onnxruntime": {"precision": "fp32", "network_p50_ms": 100.0},
               "onnxruntime-int8": {"precision": "int8", "network_p50_ms": 50.0},
               "openvino": {"precision": "bf16", "network_p50_ms": 25.0}}
    # an AMX machine: both low-precision GEMMs beat fp32
    amx = bench_backends.efficiency_shares(10.0, results, {"torch_int8_gflops": 1800.0, "torch_bf16_gflops": 1000.0},
                                           300.0)
    assert amx["onnxruntime"]["share_of_peak"] == 100.0 / 300.0
    assert amx["onnxruntime-int8"]["share_of_peak"] == 200.0 / 1800.0
    assert amx["openvino"]["share_of_peak"] == 400.0 / 1000.0
    # no VNNI / bf16 hardware: torch emulates them far below fp32; no share against those
    plain = bench_backends.efficiency_shares(10.0, results, {"torch_int8_gflops": 1.0, "torch_bf16_gflops": 35.0},
                                             174.0)
    assert plain["onnxruntime"]["share_of_peak"] == 100.0 / 174.0
    for b in ("onnxruntime-int8", "openvino"):
        assert plain[b]["share_of_peak"] is None and plain[b]["native_peak"] is False
