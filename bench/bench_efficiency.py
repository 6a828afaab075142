"""Efficiency: the network's FLOPs per pair (counted from the ONNX graph) over its time, against the
machine's fp32 GEMM peak measured in the same run with the same thread count.

FLOPs (multiply-add = 2 FLOPs) of every ``Conv``, ``ConvTranspose``, ``Gemm`` and ``MatMul`` node
of the graph as exported, with shapes from ONNX shape inference on the concrete input size (the
demo pair resized and padded per the model's input policy); the shapes that inference cannot fix
(the heads' RoI count, data-dependent) are read from one onnxruntime run on that very input with
those tensors added as graph outputs. Everything else (normalisation, element-wise, RoiAlign, NMS)
counts 0 FLOPs: the figure is the useful dense arithmetic.

Peak: the best of ``numpy.matmul`` (OpenBLAS) and an onnxruntime ``MatMul`` graph on large square
fp32 matrices, with ``T`` threads (BLAS env variables and ``intra_op_num_threads``).

Profile: onnxruntime's profiler (``SessionOptions.enable_profiling``) on the served session
options, the node time aggregated per op type, and the achieved GFLOP/s inside the convolutions
(the counted FLOPs over the time of the Conv-type kernels), which tells whether a miss comes from
slow convolutions or from time spent outside them.

    python -m bench.bench_efficiency --model MODEL.onnx [--threads 2] [--repeats 5] [--gemm-size 2048] [--json OUT]
"""

from __future__ import annotations

from bench import common  # noqa: I001 - first: pins the BLAS threads before numpy loads

if __name__ == "__main__":  # imported (run_all, tests): the importer pins
    common.pin_threads(common.threads_from_argv())

import argparse  # noqa: E402
import json  # noqa: E402
import os  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from collections import defaultdict  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

FLOP_OPS = ("Conv", "ConvTranspose", "Gemm", "MatMul")
# kernel names onnxruntime uses (after fusion / layout transforms) for the counted ops
CONV_KERNELS = {"Conv", "FusedConv", "ConvTranspose", "QLinearConv", "ConvInteger", "NhwcFusedConv",
                "Gemm", "FusedGemm", "MatMul", "FusedMatMul", "QLinearMatMul", "MatMulInteger", "NchwcConv"}


# ---------------------------------------------------------------------------------------------
# GEMM peak

def gemm_peak(threads: int, size: int = 2048, repeats: int = 5) -> dict:
    """fp32 GEMM throughput (GFLOP/s) of numpy and of onnxruntime MatMul, best of ``repeats``."""
    import onnx
    import onnxruntime as ort
    from onnx import TensorProto, helper

    rng = np.random.default_rng(0)
    a = rng.standard_normal((size, size), dtype=np.float32)
    b = rng.standard_normal((size, size), dtype=np.float32)
    flops = 2.0 * size ** 3
    a @ b  # warm-up (thread pool start)
    np_s = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        a @ b
        np_s.append(time.perf_counter() - t0)
    graph = helper.make_graph([helper.make_node("MatMul", ["A", "B"], ["C"])], "gemm",
                              [helper.make_tensor_value_info("A", TensorProto.FLOAT, [size, size]),
                               helper.make_tensor_value_info("B", TensorProto.FLOAT, [size, size])],
                              [helper.make_tensor_value_info("C", TensorProto.FLOAT, [size, size])])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 18)])
    so = ort.SessionOptions()
    so.intra_op_num_threads = threads
    so.inter_op_num_threads = 1
    sess = ort.InferenceSession(model.SerializeToString(), so, providers=["CPUExecutionProvider"])
    sess.run(None, {"A": a, "B": b})
    ort_s = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        sess.run(None, {"A": a, "B": b})
        ort_s.append(time.perf_counter() - t0)
    np_gflops = flops / min(np_s) / 1e9
    ort_gflops = flops / min(ort_s) / 1e9
    return {"size": size, "threads": threads, "numpy_gflops": np_gflops, "onnxruntime_gflops": ort_gflops,
            "numpy_gflops_median": flops / float(np.median(np_s)) / 1e9,
            "onnxruntime_gflops_median": flops / float(np.median(ort_s)) / 1e9,
            "peak_gflops": max(np_gflops, ort_gflops), "onnx": onnx.__version__}


# ---------------------------------------------------------------------------------------------
# FLOP counting

def _dims(vi) -> list[int | None]:
    shape = vi.type.tensor_type.shape
    return [d.dim_value if d.HasField("dim_value") else None for d in shape.dim]


def _node_flops(node, shape_of) -> int:
    """FLOPs of one node given ``shape_of(tensor_name) -> list[int]``."""
    attrs = {a.name: a for a in node.attribute}
    if node.op_type == "Conv":
        out = shape_of(node.output[0])
        w = shape_of(node.input[1])       # (Cout, Cin/g, *k)
        return 2 * int(np.prod(out)) * int(np.prod(w[1:]))
    if node.op_type == "ConvTranspose":
        x = shape_of(node.input[0])       # (N, Cin, *spatial)
        w = shape_of(node.input[1])       # (Cin, Cout/g, *k)
        return 2 * int(np.prod(x)) * int(np.prod(w[1:]))
    if node.op_type == "Gemm":
        a = shape_of(node.input[0])
        trans_a = attrs["transA"].i if "transA" in attrs else 0
        k = a[0] if trans_a else a[1]
        return 2 * int(np.prod(shape_of(node.output[0]))) * int(k)
    if node.op_type == "MatMul":
        a = shape_of(node.input[0])
        return 2 * int(np.prod(shape_of(node.output[0]))) * int(a[-1])
    return 0


def count_flops(model_path: Path, feed: dict[str, np.ndarray]) -> dict:
    """FLOPs per op type of one run of the graph on ``feed`` (see the module docstring)."""
    import onnx
    import onnxruntime as ort
    from onnx import helper

    proto = onnx.load(str(model_path))
    for inp in proto.graph.input:
        if inp.name in feed:
            dims = inp.type.tensor_type.shape.dim
            for d, v in zip(dims, feed[inp.name].shape):
                d.ClearField("dim_param")
                d.dim_value = int(v)
    inferred = onnx.shape_inference.infer_shapes(proto, data_prop=True)
    known: dict[str, list[int | None]] = {}
    elem: dict[str, int] = {}
    for vi in list(inferred.graph.value_info) + list(inferred.graph.input) + list(inferred.graph.output):
        known[vi.name] = _dims(vi)
        elem[vi.name] = vi.type.tensor_type.elem_type
    for init in inferred.graph.initializer:
        known[init.name] = list(init.dims)
    nodes = [n for n in inferred.graph.node if n.op_type in FLOP_OPS]

    def needed(node) -> list[str]:
        if node.op_type == "ConvTranspose":
            return [node.input[0], node.input[1]]
        return [node.output[0], node.input[0], node.input[1]]

    missing = sorted({t for n in nodes for t in needed(n)
                      if t not in known or not known[t] or any(d is None for d in known[t])})
    measured_from_run = len(missing)
    if missing:
        # read the data-dependent shapes from a run with those tensors as extra outputs
        extra = onnx.load(str(model_path))
        present = {o.name for o in extra.graph.output}
        for name in missing:
            if name not in present:
                extra.graph.output.append(helper.make_tensor_value_info(name, elem.get(name, 1) or 1, None))
        so = ort.SessionOptions()
        so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_BASIC
        so.intra_op_num_threads = int(os.environ.get("OMP_NUM_THREADS", "2"))
        with tempfile.TemporaryDirectory() as tmp:
            # saved to disk: a paper-sized graph is close to protobuf's 2 GB in-memory limit
            path = Path(tmp) / "with_outputs.onnx"
            onnx.save(extra, str(path))
            sess = ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])
            values = sess.run(missing, feed)
        for name, value in zip(missing, values):
            known[name] = list(np.shape(value))
    per_type: dict[str, int] = defaultdict(int)
    for node in nodes:
        per_type[node.op_type] += _node_flops(node, lambda t: known[t])
    total = int(sum(per_type.values()))
    return {"gflops": total / 1e9, "by_op_type_gflops": {k: v / 1e9 for k, v in sorted(per_type.items())},
            "counted_nodes": len(nodes), "shapes_from_run": measured_from_run,
            "input_shape": list(next(iter(feed.values())).shape)}


# ---------------------------------------------------------------------------------------------
# time and profile

def _session(model_path: Path, threads: int, profile_prefix: str | None = None):
    import onnxruntime as ort

    from service.inference.backends.onnxruntime import session_options

    so = session_options(threads, 1)
    if profile_prefix:
        so.enable_profiling = True
        so.profile_file_prefix = profile_prefix
    return ort.InferenceSession(str(model_path), so, providers=["CPUExecutionProvider"])


def time_network(model_path: Path, feed: dict[str, np.ndarray], threads: int, repeats: int) -> dict:
    sess = _session(model_path, threads)
    sess.run(None, feed)
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        sess.run(None, feed)
        times.append((time.perf_counter() - t0) * 1e3)
    return common.percentiles(times) | {"min": float(min(times))}


def profile_network(model_path: Path, feed: dict[str, np.ndarray] | list[dict[str, np.ndarray]], threads: int,
                    runs: int = 3) -> dict:
    """Node time per op type (ms per run) from onnxruntime's profiler. ``feed``: one input, or a
    list of inputs that a run goes through in turn (e.g. pairs of several sizes)."""
    feeds = feed if isinstance(feed, list) else [feed]
    with tempfile.TemporaryDirectory() as tmp:
        sess = _session(model_path, threads, profile_prefix=str(Path(tmp) / "ort"))
        for f in feeds:  # the warm-up pass is profiled too; dropped below by run index
            sess.run(None, f)
        for _ in range(runs):
            for f in feeds:
                sess.run(None, f)
        events = json.loads(Path(sess.end_profiling()).read_text())
    model_runs = [e for e in events if e.get("cat") == "Session" and e.get("name") == "model_run"]
    if len(model_runs) > len(feeds):
        # keep the node events of the runs after the warm-up pass
        start = model_runs[len(feeds)]["ts"]
        events = [e for e in events if e.get("ts", 0) >= start]
        model_runs = model_runs[len(feeds):]
    n_runs = max(len(model_runs) // len(feeds), 1)
    per_op: dict[str, float] = defaultdict(float)
    count: dict[str, int] = defaultdict(int)
    for e in events:
        if e.get("cat") != "Node" or not e.get("name", "").endswith("_kernel_time"):
            continue
        op = e.get("args", {}).get("op_name", "?")
        per_op[op] += e["dur"] / 1e3 / n_runs   # us -> ms per run
        count[op] += 1
    total = sum(per_op.values())
    ranked = sorted(per_op.items(), key=lambda kv: -kv[1])
    model_ms = [e["dur"] / 1e3 for e in model_runs]
    return {"runs": n_runs, "model_run_ms_median": float(np.median(model_ms)) if model_ms else None,
            "node_ms_per_run": total,
            "by_op_type": [{"op": op, "ms": ms, "share": ms / total if total else 0.0,
                            "calls_per_run": count[op] / n_runs} for op, ms in ranked],
            "conv_kernel_ms": sum(ms for op, ms in per_op.items() if op in CONV_KERNELS)}


def demo_feed(model_path: Path) -> dict[str, np.ndarray]:
    """The demo pair as network inputs per the model's input policy (the service's preprocessing)."""
    from geometry.kitti.dataset import read_rgb
    from service.inference.detector import Detector

    det = Detector(model_path, intra_op_threads=1)
    pair = common.demo_pair()
    policy = det.info.input_policy.for_camera(pair.focal_px)
    return {"left": policy.to_tensor(read_rgb(pair.left_path)), "right": policy.to_tensor(read_rgb(pair.right_path))}


def efficiency(model_path: Path, threads: int, repeats: int, peak: dict, profile_runs: int = 3) -> dict:
    feed = demo_feed(model_path)
    flops = count_flops(model_path, feed)
    timing = time_network(model_path, feed, threads, repeats)
    prof = profile_network(model_path, feed, threads, profile_runs)
    gflops = flops["gflops"]
    achieved = gflops / (timing["p50"] / 1e3)
    achieved_best = gflops / (timing["min"] / 1e3)
    conv_s = prof["conv_kernel_ms"] / 1e3
    return {"model": str(model_path), "preset": common.onnx_preset(model_path), "threads": threads,
            "flops": flops, "network_ms": timing, "achieved_gflops": achieved, "achieved_gflops_best": achieved_best,
            "peak_gflops": peak["peak_gflops"], "efficiency": achieved / peak["peak_gflops"],
            "efficiency_best": achieved_best / peak["peak_gflops"],
            "conv_kernels_gflops": gflops / conv_s if conv_s > 0 else None,
            "conv_kernels_efficiency": (gflops / conv_s) / peak["peak_gflops"] if conv_s > 0 else None,
            "conv_kernels_time_share": prof["conv_kernel_ms"] / prof["node_ms_per_run"] if prof["node_ms_per_run"] else None,
            "profile": prof}


def pair_feeds(model_path: Path, pairs: list[common.Pair]) -> list[dict[str, np.ndarray]]:
    """Network inputs of ``pairs`` per the model's input policy (the service's preprocessing)."""
    from geometry.kitti.dataset import read_rgb
    from service.inference.detector import Detector

    policy = Detector(model_path, intra_op_threads=1).info.input_policy
    feeds = []
    for p in pairs:
        camera = policy.for_camera(p.focal_px)  # the pair's calib read once
        feeds.append({"left": camera.to_tensor(read_rgb(p.left_path)), "right": camera.to_tensor(read_rgb(p.right_path))})
    return feeds


def compare_networks(baseline: Path, other: Path, feeds: list[dict[str, np.ndarray]], threads: int,
                     repeats: int) -> dict:
    """Two graphs (e.g. fp32 and int8) on the same inputs, alternating run by run so that machine
    load hits both alike; ``speedup`` = baseline p50 / other p50."""
    sessions = {"baseline": _session(baseline, threads), "other": _session(other, threads)}
    for sess in sessions.values():
        sess.run(None, feeds[0])
    times: dict[str, list[float]] = {"baseline": [], "other": []}
    for rep in range(repeats):
        for i, feed in enumerate(feeds):
            order = ("baseline", "other") if (rep + i) % 2 == 0 else ("other", "baseline")
            for name in order:
                t0 = time.perf_counter()
                sessions[name].run(None, feed)
                times[name].append((time.perf_counter() - t0) * 1e3)
    b, o = common.percentiles(times["baseline"]), common.percentiles(times["other"])
    return {"baseline": str(baseline), "other": str(other), "threads": threads, "pairs": len(feeds),
            "repeats": repeats, "baseline_ms": b, "other_ms": o, "speedup": b["p50"] / o["p50"],
            "load_average_after": common.load_average()}


def rescale(result: dict, peak_gflops: float) -> dict:
    """Re-express an :func:`efficiency` result against another peak (e.g. the best of two GEMM runs)."""
    result["peak_gflops"] = peak_gflops
    result["efficiency"] = result["achieved_gflops"] / peak_gflops
    result["efficiency_best"] = result["achieved_gflops_best"] / peak_gflops
    if result.get("conv_kernels_gflops"):
        result["conv_kernels_efficiency"] = result["conv_kernels_gflops"] / peak_gflops
    return result


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--model", action="append", required=True, help="ONNX model (repeat for several)")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--gemm-size", type=int, default=2048)
    p.add_argument("--json", type=Path)
    args = p.parse_args(argv)
    peak = gemm_peak(args.threads, args.gemm_size)
    print(f"GEMM peak ({args.threads} threads, {args.gemm_size}^2): numpy {peak['numpy_gflops']:.1f} GFLOP/s, "
          f"onnxruntime {peak['onnxruntime_gflops']:.1f} GFLOP/s")
    res = {}
    for m in args.model:
        r = efficiency(Path(m), args.threads, args.repeats, peak)
        res[Path(m).stem] = r
        print(f"{Path(m).name}: {r['flops']['gflops']:.2f} GFLOP per pair in {r['network_ms']['p50']:.1f} ms = "
              f"{r['achieved_gflops']:.1f} GFLOP/s = {100 * r['efficiency']:.1f} % of peak; convolutions alone "
              f"{100 * (r['conv_kernels_efficiency'] or 0):.1f} %, {100 * (r['conv_kernels_time_share'] or 0):.0f} % of node time")
        for row in r["profile"]["by_op_type"][:8]:
            print(f"    {row['op']:24s} {row['ms']:8.1f} ms  {100 * row['share']:5.1f} %")
    if args.json:
        common.write_json(args.json, {"machine": common.machine_record(args.threads), "gemm_peak": peak,
                                      "efficiency": res})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
