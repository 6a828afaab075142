"""The benchmark harness (bench/): FLOP counting, the overhead split, the target verdicts, the
report's hand-written part, and a real ``serve`` subprocess that the e2e and load benchmarks
drive and then stop. Timings themselves are not asserted (speed targets live in bench/)."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import onnx
import pytest
from onnx import TensorProto, helper, numpy_helper

from bench import bench_e2e, bench_efficiency, bench_load, common, run_all


def _flop_graph(path: Path) -> Path:
    """Conv -> ConvTranspose on a dynamic-size image, and a Gemm -> MatMul on a (K, 4) matrix whose K
    is data dependent (NonZero), so shape inference cannot know it."""
    rng = np.random.default_rng(0)
    inits = [numpy_helper.from_array(rng.standard_normal((8, 3, 3, 3)).astype(np.float32), "w_conv"),
             numpy_helper.from_array(rng.standard_normal((8, 4, 2, 2)).astype(np.float32), "w_deconv"),
             numpy_helper.from_array(rng.standard_normal((4, 5)).astype(np.float32), "w_gemm"),
             numpy_helper.from_array(rng.standard_normal((5, 2)).astype(np.float32), "w_mm"),
             numpy_helper.from_array(np.array(128.0, np.float32), "thr")]
    nodes = [helper.make_node("Conv", ["x", "w_conv"], ["c"], pads=[1, 1, 1, 1]),
             helper.make_node("ConvTranspose", ["c", "w_deconv"], ["d"], strides=[2, 2]),
             helper.make_node("Greater", ["x", "thr"], ["mask"]),
             helper.make_node("NonZero", ["mask"], ["nz"]),              # (4, K)
             helper.make_node("Transpose", ["nz"], ["nzt"], perm=[1, 0]),  # (K, 4)
             helper.make_node("Cast", ["nzt"], ["nzf"], to=TensorProto.FLOAT),
             helper.make_node("Gemm", ["nzf", "w_gemm"], ["g"]),          # (K, 5)
             helper.make_node("MatMul", ["g", "w_mm"], ["m"])]            # (K, 2)
    graph = helper.make_graph(
        nodes, "flops", [helper.make_tensor_value_info("x", TensorProto.FLOAT, [1, 3, "h", "w"])],
        [helper.make_tensor_value_info("d", TensorProto.FLOAT, None),
         helper.make_tensor_value_info("m", TensorProto.FLOAT, None)], inits)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 18)])
    model.ir_version = 8
    onnx.save(model, str(path))
    return path


def test_count_flops_matches_hand_formula_including_data_dependent_shapes(tmp_path):
    path = _flop_graph(tmp_path / "g.onnx")
    h, w = 10, 14
    x = np.random.default_rng(1).uniform(0, 255, (1, 3, h, w)).astype(np.float32)
    k = int((x > 128).sum())
    res = bench_efficiency.count_flops(path, {"x": x})
    by = res["by_op_type_gflops"]
    assert by["Conv"] * 1e9 == pytest.approx(2 * 8 * h * w * 3 * 3 * 3)
    assert by["ConvTranspose"] * 1e9 == pytest.approx(2 * 8 * h * w * 4 * 2 * 2)
    assert by["Gemm"] * 1e9 == pytest.approx(2 * k * 4 * 5)
    assert by["MatMul"] * 1e9 == pytest.approx(2 * k * 5 * 2)
    assert res["shapes_from_run"] > 0  # K came from the run, not from inference
    assert res["counted_nodes"] == 4


def test_profile_aggregates_node_time_per_op_type(tmp_path):
    path = _flop_graph(tmp_path / "g.onnx")
    x = np.random.default_rng(1).uniform(0, 255, (1, 3, 32, 32)).astype(np.float32)
    prof = bench_efficiency.profile_network(path, {"x": x}, threads=1, runs=2)
    ops = {r["op"] for r in prof["by_op_type"]}
    assert {"Conv", "ConvTranspose", "NonZero"} <= ops
    assert sum(r["share"] for r in prof["by_op_type"]) == pytest.approx(1.0)
    assert prof["conv_kernel_ms"] > 0 and prof["runs"] == 2


def test_gemm_peak_is_positive_and_consistent():
    peak = bench_efficiency.gemm_peak(threads=1, size=128, repeats=2)
    assert peak["peak_gflops"] == max(peak["numpy_gflops"], peak["onnxruntime_gflops"]) > 0


def test_overhead_split_sums_to_the_client_total():
    timing = {"decode": 10.0, "preprocess": 5.0, "network": 60.0, "estimate": 8.0, "align": 2.0, "total": 90.0}
    rows = [{"group": "demo", "pair": "p", "status": 200, "client_ms": 100.0, "timing": timing, "objects": 3},
            {"group": "demo", "pair": "p", "status": 503, "client_ms": 1.0, "timing": {}, "objects": 0}]
    s = bench_e2e._summarise(rows)
    assert s["requests"] == 2 and s["errors"] == 1
    o = s["overhead"]
    assert o["non_network_share"] == pytest.approx(0.4)
    parts = o["share_of_client_total"]
    assert parts == pytest.approx({"decode": 0.1, "preprocess": 0.05, "geometry": 0.1, "server_other": 0.05,
                                   "transport": 0.1})
    assert o["network_share"] + sum(parts.values()) == pytest.approx(1.0)


def _results(p50_ms: float, random_weights: bool) -> dict:
    stage = lambda v: {"p50": v, "p95": v, "n": 1, "mean": v}  # noqa: E731
    group = {"requests": 1, "errors": 0, "objects_mean": 1.0, "client_ms": stage(p50_ms),
             "stages_ms": {s: stage(p50_ms / 10) for s in ("decode", "preprocess", "estimate", "align")}
             | {"network": stage(p50_ms * 0.5), "total": stage(p50_ms * 0.9)},
             "overhead": {"non_network_share": 0.5, "network_share": 0.5,
                          "share_of_client_total": {k: 0.1 for k in ("decode", "preprocess", "geometry",
                                                                     "server_other", "transport")}}}
    e2e = {label: {"demo": group, "synthetic": group, "all": group, "rows": []} for label in ("lite_fp32", "lite_int8")}
    return {"e2e": e2e, "models": {"lite_fp32": {"path": "/x/lite.onnx", "bytes": 1, "random_weights": random_weights},
                                   "lite_int8": {"path": "/x/lite.int8.onnx", "bytes": 1,
                                                 "random_weights": random_weights}},
            "int8_accuracy": {"ap3d_moderate_drop": 0.5, "ap3d05_moderate_drop": 0.0,
                              "lite_fp32": {"frames": 1, **{k: [50, 40, 30] for k in ("2d@0.7", "bev@0.7", "3d@0.7", "3d@0.5")}},
                              "lite_int8": {"frames": 1, **{k: [1, 2, 3] for k in ("2d@0.7", "bev@0.7", "3d@0.7", "3d@0.5")}}},
            "machine_start": {"threads": 2}, "errors": {}}


def test_target_verdicts_pass_miss_and_not_meaningful():
    fast = {r["target"]: r for r in run_all.evaluate_targets(_results(200.0, random_weights=False))}
    slow = {r["target"]: r for r in run_all.evaluate_targets(_results(300.0, random_weights=True))}
    e2e_key = next(k for k in fast if k.startswith("lite fp32 end-to-end"))
    assert fast[e2e_key]["status"] == "pass" and slow[e2e_key]["status"] == "MISS"
    overhead_key = next(k for k in fast if k.startswith("non-network overhead"))
    assert fast[overhead_key]["status"] == "MISS"  # 50 % > 15 %
    ap_key = next(k for k in fast if k.startswith("int8 AP_3d"))
    assert fast[ap_key]["status"] == "pass" and slow[ap_key]["status"] == "n/a"
    # a trained model too weak for a 1-point comparison is not a pass either
    weak = _results(200.0, random_weights=False)
    weak["int8_accuracy"]["lite_fp32"]["3d@0.7"] = [1.0, 0.4, 0.3]
    assert next(r for r in run_all.evaluate_targets(weak) if r["target"] == ap_key)["status"] == "n/a"
    speed_key = next(k for k in fast if k.startswith("int8 vs fp32"))
    assert fast[speed_key]["status"] == "MISS"  # the same network time: 1.0x
    # sections that did not run are reported as such, never as a pass
    assert all(r["status"] == "not run" for r in run_all.evaluate_targets({}) if "onnxruntime" in r["target"])


def test_report_keeps_the_hand_written_part(tmp_path):
    out = tmp_path / "BENCHMARKS.md"
    out.write_text("old generated text\n" + run_all.HAND_WRITTEN_MARK + "\n\nmy notes: why int8 is slow\n")
    run_all.write_report(_results(200.0, random_weights=True), out)
    text = out.read_text()
    assert "old generated text" not in text
    assert "my notes: why int8 is slow" in text and text.count(run_all.HAND_WRITTEN_MARK) == 1
    assert "| **pass** |" in text and "**Random weights: lite_fp32, lite_int8.**" in text


@pytest.fixture(scope="module")
def contract_onnx(tmp_path_factory) -> Path:
    from tests.support.contract_model import build_contract_model

    return build_contract_model(tmp_path_factory.mktemp("bench_models") / "contract.onnx", scale=0.5)


def test_e2e_and_load_against_a_real_serve_process_which_is_stopped(contract_onnx, monkeypatch):
    """One real ``stereo-rcnn serve`` per run (the contract graph), driven over loopback HTTP."""
    started = []
    real_enter = common.Server.__enter__

    def spy(self):
        started.append(self)
        return real_enter(self)

    monkeypatch.setattr(common.Server, "__enter__", spy)
    import cv2

    demo = common.demo_pair()
    height, width = cv2.imread(str(demo.left_path)).shape[:2]
    res = bench_e2e.run({"contract": contract_onnx}, [], demo, demo_repeats=2, threads=1, progress=False)
    r = res["contract"]
    assert r["demo"]["requests"] == 2 and r["demo"]["errors"] == 0
    assert r["all"]["stages_ms"]["network"]["p50"] > 0 and r["image"] == {"width": width, "height": height}
    load = bench_load.run(contract_onnx, clients=[3], duration_s=1.5, max_queue=0, configs=((1, 1),))
    row = load["results"][0]
    assert row["ok"] > 0 and row["other_errors"] == 0
    assert row["ok"] + row["rejected_503"] == row["requests"]
    assert len(started) == 2
    for server in started:
        assert server.proc.poll() is not None
        with pytest.raises(ProcessLookupError):  # no worker of its process group is left
            os.killpg(server.proc.pid, 0)


def test_compare_networks_alternates_and_counts_every_run(tmp_path):
    path = _flop_graph(tmp_path / "g.onnx")
    feeds = [{"x": np.full((1, 3, 16, 16), v, np.float32)} for v in (0.0, 200.0)]
    res = bench_efficiency.compare_networks(path, path, feeds, threads=1, repeats=3)
    assert res["baseline_ms"]["n"] == res["other_ms"]["n"] == 6
    assert res["speedup"] == pytest.approx(res["baseline_ms"]["p50"] / res["other_ms"]["p50"])


def test_profile_over_several_inputs_counts_passes_after_the_warm_up(tmp_path):
    path = _flop_graph(tmp_path / "g.onnx")
    rng = np.random.default_rng(2)
    feeds = [{"x": rng.uniform(0, 255, (1, 3, s, s)).astype(np.float32)} for s in (32, 48)]
    prof = bench_efficiency.profile_network(path, feeds, threads=1, runs=2)
    assert prof["runs"] == 2
    assert sum(r["share"] for r in prof["by_op_type"]) == pytest.approx(1.0)
    conv = next(r for r in prof["by_op_type"] if r["op"] == "Conv")
    assert conv["calls_per_run"] == pytest.approx(2.0)  # one Conv per input, two inputs per pass
