"""Backends side by side: network and end-to-end /detect p50 per backend, in one run, alternating.

One ``stereo-rcnn serve`` subprocess per backend (1 worker, ``--threads T``), all on the same
model file, all up at once; every pair is posted to each server in turn (the order rotates per
pair), so load that drifts during the run hits every backend alike. Client wall clock (httpx)
and the response's ``timing_ms`` stages give, per backend:

- network p50, end-to-end p50, and the ratio to the ``onnxruntime`` reference (fp32);
- the non-network share of the end-to-end time and its profile: receive (the upload and the
  multipart parsing, before the handler), decode, preprocess, estimate, align, the rest of the
  handler (checks, result document) and transport (client time minus receive and the handler's
  ``total``: the client's multipart encoding, HTTP, the response's validation, JSON encoding and
  parsing);
- the reference's objects (score >= 0.5) returned with a left box at IoU >= 0.9;
- then, in this process, the network alone with the backends alternating on the same inputs:
  p50 wall time and p50 CPU time of the process (the steadier measure on a shared machine).

GEMM peaks measured here, with the same thread count, before the servers start: fp32 (numpy
OpenBLAS), bf16 (``torch.matmul`` on bfloat16, oneDNN) and int8 (``torch._int_mm``, int8 x int8
-> int32); each backend's network GFLOP/s (graph FLOPs of bench_efficiency over its network p50)
is set against the peak of its own precision.

    python -m bench.experiments.bench_backends --model M.onnx [--backends onnxruntime onnxruntime-int8 openvino]
        [--synthetic 10] [--demo-repeats 5] [--threads 2] [--json OUT]
"""

from __future__ import annotations

from bench import common  # noqa: I001 - first: pins the BLAS threads before numpy loads

if __name__ == "__main__":
    common.pin_threads(common.threads_from_argv())

import argparse  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

REFERENCE = "onnxruntime"
STAGES = ("decode", "preprocess", "network", "estimate", "align")
PRECISION_PEAK = {"fp32": "fp32", "bf16": "bf16", "int8": "int8"}


def low_precision_peaks(threads: int, size: int = 2048, repeats: int = 5) -> dict:
    """bf16 and int8 GEMM GFLOP/s (GOP/s) of torch on this CPU, best of ``repeats``."""
    import torch

    torch.set_num_threads(threads)
    flops = 2.0 * size ** 3
    out = {"size": size, "threads": threads, "torch": torch.__version__}
    g = torch.Generator().manual_seed(0)
    cases = {
        "fp32": (lambda: (torch.randn(size, size, generator=g), torch.randn(size, size, generator=g)), torch.matmul),
        "bf16": (lambda: (torch.randn(size, size, generator=g).bfloat16(),
                          torch.randn(size, size, generator=g).bfloat16()), torch.matmul),
        "int8": (lambda: (torch.randint(-128, 127, (size, size), dtype=torch.int8, generator=g),
                          torch.randint(-128, 127, (size, size), dtype=torch.int8, generator=g)), torch._int_mm),
    }
    for name, (make, fn) in cases.items():
        a, b = make()
        fn(a, b)
        times = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            fn(a, b)
            times.append(time.perf_counter() - t0)
        out[f"torch_{name}_gflops"] = flops / min(times) / 1e9
    return out


def matched(ref_objects: list[dict], objects: list[dict]) -> tuple[int, int]:
    """(reference objects with score >= 0.5, of them returned with the same class at left-box IoU >= 0.9)."""
    from bench.experiments.bench_backend_accuracy import box_iou

    ref = [o for o in ref_objects if o["score"] >= 0.5]
    if not ref:
        return 0, 0
    if not objects:
        return len(ref), 0
    iou = box_iou(np.array([o["box_left"] for o in ref]), np.array([o["box_left"] for o in objects]))
    same = np.array([[r["class"] == o["class"] for o in objects] for r in ref])
    return len(ref), int(((iou * same).max(axis=1) >= 0.9).sum())


def run(model: Path, backends: list[str], pairs: list[common.Pair], demo_repeats: int, threads: int) -> dict:
    import httpx

    names = [REFERENCE] + [b for b in backends if b != REFERENCE]
    items = [common.demo_pair()] * demo_repeats + pairs
    blobs = {p.name: common.pair_bytes(p) for p in items}
    rows = {b: [] for b in names}
    servers = {b: common.Server(model, threads=threads, backend=b, max_concurrent=1) for b in names}
    entered = []
    try:
        for b, server in servers.items():
            entered.append(server.__enter__())
        with httpx.Client(timeout=300.0) as client:
            for b, server in servers.items():  # warm-up: first-run allocations, OpenVINO's first inference
                for _ in range(2):
                    common.post_detect(client, server.url, blobs[items[0].name]).raise_for_status()
            model_docs = {b: client.get(s.url + "/v1/model").json() for b, s in servers.items()}
            for k, pair in enumerate(items):
                order = names[k % len(names):] + names[:k % len(names)]
                docs = {}
                for b in order:
                    t0 = time.perf_counter()
                    resp = common.post_detect(client, servers[b].url, blobs[pair.name])
                    wall = (time.perf_counter() - t0) * 1e3
                    resp.raise_for_status()
                    docs[b] = resp.json()
                    rows[b].append({"pair": pair.name, "client_ms": wall, **docs[b]["timing_ms"]})
                for b in names:
                    n, m = matched(docs[REFERENCE]["objects"], docs[b]["objects"])
                    rows[b][-1].update(ref_objects=n, matched=m, objects=len(docs[b]["objects"]))
    finally:
        for server in entered:
            server.__exit__(None, None, None)
    out = {}
    for b in names:
        r = rows[b]
        col = lambda key: np.array([x[key] for x in r], dtype=float)  # noqa: E731
        client_ms, total = col("client_ms"), col("total")
        stages = {s: float(np.median(col(s))) for s in STAGES}
        rest = total - sum(col(s) for s in STAGES)
        receive = col("receive") if all("receive" in x for x in r) else np.zeros(len(r))
        n_ref, n_match = int(col("ref_objects").sum()), int(col("matched").sum())
        out[b] = {"requests": len(r), "precision": model_docs[b].get("precision"),
                  "runtime": (model_docs[b].get("backend") or {}).get("runtime"),
                  "client_p50_ms": float(np.median(client_ms)), "client_p95_ms": float(np.percentile(client_ms, 95)),
                  "network_p50_ms": stages["network"], "stages_p50_ms": stages,
                  "handler_rest_p50_ms": float(np.median(rest)),
                  "receive_p50_ms": float(np.median(receive)),
                  "transport_p50_ms": float(np.median(client_ms - total - receive)),
                  "overhead_share_p50": float(np.median((client_ms - col("network")) / client_ms)),
                  "ref_objects": n_ref, "matched": n_match, "rows": r}
    ref = out[REFERENCE]
    for b in names:
        out[b]["e2e_speedup"] = ref["client_p50_ms"] / out[b]["client_p50_ms"]
        out[b]["network_speedup"] = ref["network_p50_ms"] / out[b]["network_p50_ms"]
    return out


def network_alone(model: Path, backends: list[str], pairs: list[common.Pair], threads: int, repeats: int) -> dict:
    """The network alone in this process, backends alternating on the same inputs: p50 wall ms and
    p50 process CPU ms (all threads; CPU time grows far less than wall time when other jobs share
    the cores, so its ratios are the steadier speed measure on a loaded machine)."""
    from geometry.kitti.dataset import read_rgb
    from service.inference.backends import BackendOptions
    from service.inference.detector import Detector

    # "NAME@dynamic": an OpenVINO backend without its fixed-shape compiles (static_shapes=0)
    dets = {b: Detector(model, intra_op_threads=threads, backend=b.split("@")[0],
                        static_shapes=0 if b.endswith("@dynamic") else BackendOptions.static_shapes)
            for b in backends}
    policy = dets[backends[0]].info.input_policy
    feeds = [(policy.to_tensor(read_rgb(p.left_path)), policy.to_tensor(read_rgb(p.right_path))) for p in pairs]
    wall = {b: [] for b in backends}
    cpu = {b: [] for b in backends}
    for b in backends:
        dets[b].run_network(*feeds[0])  # warm-up
    for k in range(repeats):
        for j, feed in enumerate(feeds):
            shift = (k + j) % len(backends)
            for b in backends[shift:] + backends[:shift]:
                w0, c0 = time.perf_counter(), time.process_time()
                dets[b].run_network(*feed)
                wall[b].append((time.perf_counter() - w0) * 1e3)
                cpu[b].append((time.process_time() - c0) * 1e3)
    ref_w, ref_c = float(np.median(wall[backends[0]])), float(np.median(cpu[backends[0]]))
    return {b: {"runs": len(wall[b]), "wall_p50_ms": float(np.median(wall[b])), "cpu_p50_ms": float(np.median(cpu[b])),
                "wall_speedup": ref_w / float(np.median(wall[b])), "cpu_speedup": ref_c / float(np.median(cpu[b]))}
            for b in backends}


def efficiency_rows(model: Path, results: dict, peaks: dict, fp32_peak: float) -> dict:
    """Network GFLOP/s per backend against the GEMM peak of its precision."""
    from bench.bench_efficiency import count_flops, demo_feed

    return efficiency_shares(count_flops(model, demo_feed(model))["gflops"], results, peaks, fp32_peak)


def efficiency_shares(gflop: float, results: dict, peaks: dict, fp32_peak: float) -> dict:
    """:func:`efficiency_rows` for a graph of ``gflop`` per pair. A low-precision peak measured
    below the fp32 one means this CPU has no native path for that GEMM (torch then emulates it,
    e.g. ``_int_mm`` without VNNI or AMX), not a ceiling for the backend (onnxruntime's int8
    kernels still use AVX-512BW there): its share is left out (None, ``native_peak`` False)."""
    out = {"gflop_per_pair": gflop}
    for b, r in results.items():
        precision = r["precision"] or "fp32"
        peak = fp32_peak if precision == "fp32" else peaks.get(f"torch_{PRECISION_PEAK.get(precision, 'fp32')}_gflops")
        native = peak is not None and (precision == "fp32" or peak >= fp32_peak)
        achieved = gflop / (r["network_p50_ms"] / 1e3)
        out[b] = {"precision": precision, "gflops": achieved, "peak_gflops": peak, "native_peak": native,
                  "share_of_peak": achieved / peak if peak and native else None}
    return out


def markdown(res: dict) -> str:
    r, eff, peaks = res["backends"], res["efficiency"], res["peaks"]
    L = [f"Model `{res['model']}`; {res['pairs']} pairs per backend (demo x {res['demo_repeats']} + "
         f"{res['synthetic']} synthetic 1242x375), {res['threads']} threads each; load average "
         f"{res['load_start']} at the start, {res['load_end']} at the end.", "",
         "| backend | precision | network p50 ms | end-to-end p50 / p95 ms | network speed-up | end-to-end speed-up |"
         " non-network share | receive | decode | preprocess | estimate | align | handler rest | transport |"
         " reference objects kept (IoU >= 0.9) |",
         "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for b, x in r.items():
        s = x["stages_p50_ms"]
        L.append(f"| {b} | {x['precision']} | {x['network_p50_ms']:.0f} | {x['client_p50_ms']:.0f} / "
                 f"{x['client_p95_ms']:.0f} | {x['network_speedup']:.2f}x | {x['e2e_speedup']:.2f}x | "
                 f"{100 * x['overhead_share_p50']:.0f} % | {x['receive_p50_ms']:.1f} | {s['decode']:.1f} | "
                 f"{s['preprocess']:.1f} | "
                 f"{s['estimate']:.1f} | {s['align']:.1f} | {x['handler_rest_p50_ms']:.1f} | "
                 f"{x['transport_p50_ms']:.1f} | {x['matched']}/{x['ref_objects']} |")
    L += ["", f"Network alone, in one process, backends alternating on the same {res['alone_pairs']} inputs "
          f"x {res['alone_repeats']}:", "",
          "| backend | runs | wall p50 ms | CPU p50 ms (all threads) | wall speed-up | CPU speed-up |",
          "|---|---|---|---|---|---|"]
    for b, x in res["network_alone"].items():
        L.append(f"| {b} | {x['runs']} | {x['wall_p50_ms']:.0f} | {x['cpu_p50_ms']:.0f} | {x['wall_speedup']:.2f}x | "
                 f"{x['cpu_speedup']:.2f}x |")
    L += ["", f"GEMM peaks ({peaks['size']}x{peaks['size']}, {peaks['threads']} threads, best of 5): fp32 numpy "
          f"{res['fp32_peak']['numpy_gflops']:.0f} GFLOP/s, onnxruntime {res['fp32_peak']['onnxruntime_gflops']:.0f}, "
          f"torch {peaks['torch_fp32_gflops']:.0f}; bf16 torch {peaks['torch_bf16_gflops']:.0f}; int8 torch "
          f"`_int_mm` {peaks['torch_int8_gflops']:.0f} GOP/s.", "",
          f"| backend | precision | GFLOP/pair | network GFLOP/s | peak of its precision | share of that peak |",
          "|---|---|---|---|---|---|"]
    for b in r:
        e = eff[b]
        share = (f"{100 * e['share_of_peak']:.0f} %" if e["share_of_peak"] else
                 "n/a (below the fp32 peak: no native GEMM of this precision here)" if not e.get("native_peak", True)
                 else "n/a")
        L.append(f"| {b} | {e['precision']} | {eff['gflop_per_pair']:.2f} | {e['gflops']:.0f} | "
                 f"{e['peak_gflops']:.0f} | {share} |")
    return "\n".join(L)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--model", default=str(common.REPO / "service" / "models" / "default.onnx"))
    p.add_argument("--backends", nargs="+", default=["onnxruntime", "onnxruntime-int8", "openvino", "openvino-mixed"])
    p.add_argument("--synthetic", type=int, default=10)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--demo-repeats", type=int, default=5)
    p.add_argument("--alone-repeats", type=int, default=3, help="rounds of the network-alone section")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--alone-dynamic", action="store_true",
                   help="network-alone section: also each OpenVINO backend on its dynamic-shape compile only")
    p.add_argument("--json", default=None)
    args = p.parse_args(argv)
    from bench.experiments.bench_backend_accuracy import ensure_int8
    from bench.bench_efficiency import gemm_peak

    model = Path(args.model)
    if "onnxruntime-int8" in args.backends:
        ensure_int8(model)
    load_start = common.load_average()
    fp32_peak = gemm_peak(args.threads)
    peaks = low_precision_peaks(args.threads)
    pairs = common.synthetic_pairs(args.synthetic, args.seed) if args.synthetic else []
    results = run(model, args.backends, pairs, args.demo_repeats, args.threads)
    names = [REFERENCE] + [b for b in args.backends if b != REFERENCE]
    alone_pairs = [common.demo_pair()] + pairs[:3]
    alone_names = names + ([f"{b}@dynamic" for b in names if b.startswith("openvino")] if args.alone_dynamic else [])
    alone = network_alone(model, alone_names, alone_pairs, args.threads, args.alone_repeats)
    res = {"model": str(model), "threads": args.threads, "pairs": args.demo_repeats + len(pairs),
           "demo_repeats": args.demo_repeats, "synthetic": len(pairs), "load_start": load_start,
           "fp32_peak": fp32_peak, "peaks": peaks, "backends": results, "network_alone": alone,
           "alone_pairs": len(alone_pairs), "alone_repeats": args.alone_repeats,
           "efficiency": efficiency_rows(model, results, peaks, max(fp32_peak["peak_gflops"],
                                                                   peaks["torch_fp32_gflops"])),
           "load_end": common.load_average(), "machine": common.machine_record(args.threads)}
    print(markdown(res))
    if args.json:
        common.write_json(Path(args.json), res)
    return 0


if __name__ == "__main__":
    sys.exit(main())
