"""onnxruntime session configurations for the default backend: speed of the network and equality of its outputs.

The served configuration (:func:`service.inference.backends.onnxruntime.session_options`: graph
optimisation ALL, no memory arena, sleeping thread pools, sequential execution, pre-packed
weights) against one change at a time, all sessions on the same fp32 model and the same network
inputs (the demo pair + synthetic pairs, resized and padded by the model's input policy), the
configurations alternating input by input. Per configuration: p50 wall and p50 process CPU time
(all threads) of the network, and the largest difference of its outputs from the served
configuration's (an fp32 configuration that changes no output keeps the accuracy by
construction; one that does would need the accuracy gate of `stereo-rcnn gate-backends`).

    python -m bench.experiments.bench_ort_config [--model M.onnx] [--threads 2] [--synthetic 3] [--rounds 4] [--json OUT]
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


def configurations(threads: int) -> dict:
    """name -> a function returning the SessionOptions of that configuration."""
    import onnxruntime as ort

    from service.inference.backends.onnxruntime import session_options

    def served():
        return session_options(threads, 1)

    def change(fn):
        def make():
            so = served()
            fn(so)
            return so
        return make

    def entry(key, value):
        return change(lambda so: so.add_session_config_entry(key, value))

    return {
        "served": served,
        "arena on": change(lambda so: setattr(so, "enable_cpu_mem_arena", True)),
        "spinning on": change(lambda so: (so.add_session_config_entry("session.intra_op.allow_spinning", "1"))),
        "memory pattern off": change(lambda so: setattr(so, "enable_mem_pattern", False)),
        "optimisation EXTENDED": change(lambda so: setattr(so, "graph_optimization_level",
                                                           ort.GraphOptimizationLevel.ORT_ENABLE_EXTENDED)),
        "optimisation BASIC": change(lambda so: setattr(so, "graph_optimization_level",
                                                        ort.GraphOptimizationLevel.ORT_ENABLE_BASIC)),
        "pre-packing off": entry("session.disable_prepacking", "1"),
        "denormals as zero": entry("session.set_denormal_as_zero", "1"),
        "1 intra-op thread": lambda: session_options(1, 1),
    }


def run(model: Path, threads: int, pairs: list[common.Pair], rounds: int) -> dict:
    import onnxruntime as ort

    from geometry.kitti.dataset import read_rgb
    from service.inference.detector import Detector

    policy = Detector(model, intra_op_threads=threads).info.input_policy
    feeds = [{"left": policy.to_tensor(read_rgb(p.left_path)), "right": policy.to_tensor(read_rgb(p.right_path))}
             for p in pairs]
    data = model.read_bytes()
    confs = configurations(threads)
    sessions = {name: ort.InferenceSession(data, make(), providers=["CPUExecutionProvider"])
                for name, make in confs.items()}
    names = list(sessions)
    outputs = [o.name for o in sessions["served"].get_outputs()]
    reference = [sessions["served"].run(outputs, f) for f in feeds]
    diff = {n: 0.0 for n in names}
    same_counts = {n: True for n in names}
    for n in names:
        sessions[n].run(outputs, feeds[0])  # warm-up
        for f, ref in zip(feeds, reference):
            got = sessions[n].run(outputs, f)
            for a, b in zip(got, ref):
                if a.shape != b.shape:
                    same_counts[n] = False
                elif a.size and np.issubdtype(a.dtype, np.floating):
                    diff[n] = max(diff[n], float(np.abs(a.astype(np.float64) - b).max()))
    wall = {n: [] for n in names}
    cpu = {n: [] for n in names}
    for r in range(rounds):
        for j, f in enumerate(feeds):
            shift = (r + j) % len(names)
            for n in names[shift:] + names[:shift]:
                w0, c0 = time.perf_counter(), time.process_time()
                sessions[n].run(outputs, f)
                wall[n].append((time.perf_counter() - w0) * 1e3)
                cpu[n].append((time.process_time() - c0) * 1e3)
    ref_w, ref_c = float(np.median(wall["served"])), float(np.median(cpu["served"]))
    return {n: {"runs": len(wall[n]), "wall_p50_ms": float(np.median(wall[n])), "cpu_p50_ms": float(np.median(cpu[n])),
                "wall_speedup": ref_w / float(np.median(wall[n])), "cpu_speedup": ref_c / float(np.median(cpu[n])),
                "max_abs_output_diff": diff[n], "same_output_shapes": same_counts[n]} for n in names}


def markdown(res: dict) -> str:
    L = [f"Model `{res['model']}`, {res['threads']} threads, {res['inputs']} inputs x {res['rounds']} rounds, "
         f"onnxruntime {res['onnxruntime']}; load average {res['load_start']} at the start, {res['load_end']} at the end.",
         "", "| configuration | runs | wall p50 ms | CPU p50 ms | wall speed-up | CPU speed-up | same output shapes |"
         " largest output difference |", "|---|---|---|---|---|---|---|---|"]
    for n, x in res["configs"].items():
        L.append(f"| {n} | {x['runs']} | {x['wall_p50_ms']:.1f} | {x['cpu_p50_ms']:.1f} | {x['wall_speedup']:.2f}x | "
                 f"{x['cpu_speedup']:.2f}x | {x['same_output_shapes']} | {x['max_abs_output_diff']:.2g} |")
    return "\n".join(L)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--model", default=str(common.REPO / "service" / "models" / "default.onnx"))
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--synthetic", type=int, default=3)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--rounds", type=int, default=4)
    p.add_argument("--json", default=None)
    args = p.parse_args(argv)
    import onnxruntime as ort

    pairs = [common.demo_pair()] + (common.synthetic_pairs(args.synthetic, args.seed) if args.synthetic else [])
    load_start = common.load_average()
    configs = run(Path(args.model), args.threads, pairs, args.rounds)
    res = {"model": args.model, "threads": args.threads, "inputs": len(pairs), "rounds": args.rounds,
           "onnxruntime": ort.__version__, "load_start": load_start, "load_end": common.load_average(),
           "configs": configs, "machine": common.machine_record(args.threads)}
    print(markdown(res))
    if args.json:
        common.write_json(Path(args.json), res)
    return 0


if __name__ == "__main__":
    sys.exit(main())
