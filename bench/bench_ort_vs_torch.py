"""onnxruntime against PyTorch eager: the same checkpoint, the same inputs, the same thread count.

For each preset: the checkpoint (``--checkpoint PRESET=CKPT``, default a cached random-weight one,
see bench/common.py) is loaded with :func:`model.checkpoint.load_checkpoint` (eval mode,
``torch.no_grad``, ``torch.set_num_threads(T)``), and its ONNX export (``--onnx PRESET=MODEL``,
default exported from that checkpoint) runs in an onnxruntime session with the service's own
options (:func:`service.inference.backends.onnxruntime.session_options`, ``intra_op_num_threads=T``). Inputs are network
inputs (resized and padded per the preset) of the demo pair and synthetic pairs. The two runtimes
alternate pair by pair, so machine load (shared machine) hits both alike. Reports median and p95
per runtime and the ratio ``torch / onnxruntime`` of the medians (> 1: onnxruntime is faster).

    python -m bench.bench_ort_vs_torch [--presets lite paper] [--pairs 4] [--repeats 3] [--threads 2]
        [--checkpoint lite=CKPT --onnx lite=MODEL.onnx] [--json OUT]
"""

from __future__ import annotations

from bench import common  # noqa: I001 - first: pins the BLAS threads before numpy loads

if __name__ == "__main__":  # imported (run_all, tests): the importer pins
    common.pin_threads(common.threads_from_argv())

import argparse  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
from tqdm import tqdm  # noqa: E402


def _inputs(cfg, pairs: list[common.Pair]) -> list[tuple[str, np.ndarray, np.ndarray]]:
    from export.parity import network_inputs
    from geometry.kitti.dataset import read_rgb

    out = []
    for pair in pairs:
        left, right = network_inputs(read_rgb(pair.left_path), read_rgb(pair.right_path), cfg, pair.focal_px)
        out.append((pair.name, left, right))
    return out


def torch_profile(model, left: np.ndarray, right: np.ndarray, top: int = 10) -> list[dict]:
    """Self CPU time per aten op of one eager run (torch.profiler): where PyTorch's time goes."""
    import torch
    from torch.profiler import ProfilerActivity, profile

    with torch.no_grad(), profile(activities=[ProfilerActivity.CPU]) as prof:
        model(torch.from_numpy(left), torch.from_numpy(right))
    rows = sorted(prof.key_averages(), key=lambda e: -e.self_cpu_time_total)
    total = sum(e.self_cpu_time_total for e in rows) or 1.0
    return [{"op": e.key, "self_ms": e.self_cpu_time_total / 1e3, "share": e.self_cpu_time_total / total,
             "calls": int(e.count)} for e in rows[:top]]


def compare_preset(checkpoint: Path, onnx_path: Path, pairs: list[common.Pair], *, repeats: int, threads: int,
                   progress: bool = True, profile: bool = False) -> dict:
    """Time torch eager and onnxruntime on the same weights and inputs (see module docstring)."""
    import onnxruntime as ort
    import torch

    from export.parity import run_onnx, run_torch
    from model.checkpoint import load_checkpoint
    from service.inference.backends.onnxruntime import session_options

    torch.set_num_threads(threads)
    model, cfg, _ = load_checkpoint(checkpoint)
    session = ort.InferenceSession(str(onnx_path), session_options(threads, 1), providers=["CPUExecutionProvider"])
    inputs = _inputs(cfg, pairs)
    name, left, right = inputs[0]
    run_torch(model, left, right)  # warm-up: allocator, lazy init
    run_onnx(session, left, right)
    torch_ms, ort_ms, counts = [], [], []
    load_before = common.load_average()
    steps = [(r, i) for r in range(repeats) for i in range(len(inputs))]
    for rep, i in tqdm(steps, desc=f"ort-vs-torch {cfg.name}", unit="pair", disable=not progress):
        name, left, right = inputs[i]
        # alternate which runtime goes first, so neither always runs on a warmer cache
        order = ("torch", "ort") if (rep + i) % 2 == 0 else ("ort", "torch")
        n = {}
        for which in order:
            t0 = time.perf_counter()
            dets = run_torch(model, left, right) if which == "torch" else run_onnx(session, left, right)
            ms = (time.perf_counter() - t0) * 1e3
            (torch_ms if which == "torch" else ort_ms).append(ms)
            n[which] = len(dets)
        counts.append((n["torch"], n["ort"]))
    t, o = common.percentiles(torch_ms), common.percentiles(ort_ms)
    prof = torch_profile(model, *inputs[0][1:]) if profile else None
    return {"torch_profile": prof, "preset": cfg.name, "checkpoint": str(checkpoint), "onnx": str(onnx_path), "threads": threads,
            "input_sizes": sorted({f"{x[1].shape[3]}x{x[1].shape[2]}" for x in inputs}),
            "pairs": len(inputs), "repeats": repeats, "torch_ms": t, "onnxruntime_ms": o,
            "ratio_torch_over_ort": t["p50"] / o["p50"],
            "same_detection_counts": all(a == b for a, b in counts),
            "load_average_before": load_before, "load_average_after": common.load_average()}


def _kv(items: list[str] | None) -> dict[str, Path]:
    out = {}
    for item in items or []:
        key, _, value = item.partition("=")
        if not value:
            raise SystemExit(f"expected PRESET=PATH, got {item!r}")
        out[key] = Path(value)
    return out


def run(presets: list[str], pairs: list[common.Pair], *, repeats: int, threads: int,
        checkpoints: dict[str, Path] | None = None, onnx: dict[str, Path] | None = None,
        repeats_per_preset: dict[str, int] | None = None, pairs_per_preset: dict[str, int] | None = None,
        profile: tuple[str, ...] = ()) -> dict:
    results = {}
    for preset in presets:
        ckpt = (checkpoints or {}).get(preset) or common.random_checkpoint(preset)
        model = (onnx or {}).get(preset)
        if model is None:
            if (checkpoints or {}).get(preset):
                raise SystemExit(f"--checkpoint {preset}=... needs its export as --onnx {preset}=...")
            model = common.random_onnx(preset)
        n = (pairs_per_preset or {}).get(preset, len(pairs))
        results[preset] = compare_preset(ckpt, model, pairs[:n], threads=threads,
                                         repeats=(repeats_per_preset or {}).get(preset, repeats),
                                         profile=preset in profile)
    return results


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--presets", nargs="+", default=["lite", "paper"])
    p.add_argument("--pairs", type=int, default=4, help="the demo pair plus this many - 1 synthetic pairs")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--checkpoint", action="append", help="PRESET=CKPT (default: random weights, cached)")
    p.add_argument("--onnx", action="append", help="PRESET=MODEL.onnx, the export of that checkpoint")
    p.add_argument("--profile", nargs="*", default=[], help="presets to profile once with torch.profiler")
    p.add_argument("--json", type=Path)
    args = p.parse_args(argv)
    pairs = [common.demo_pair()] + (common.synthetic_pairs(args.pairs - 1) if args.pairs > 1 else [])
    res = run(args.presets, pairs, repeats=args.repeats, threads=args.threads,
              checkpoints=_kv(args.checkpoint), onnx=_kv(args.onnx), profile=tuple(args.profile))
    for preset, r in res.items():
        print(f"{preset}: torch p50 {r['torch_ms']['p50']:.1f} ms, onnxruntime p50 {r['onnxruntime_ms']['p50']:.1f} ms,"
              f" ratio {r['ratio_torch_over_ort']:.2f}x ({r['threads']} threads, inputs {r['input_sizes']})")
    if args.json:
        common.write_json(args.json, {"machine": common.machine_record(args.threads), "ort_vs_torch": res})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
