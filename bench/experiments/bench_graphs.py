"""Two graphs of one model (e.g. the same weights from two exporter versions), in one run: do they
give the same outputs, how fast is each network, and where does onnxruntime spend its time?

    python -m bench.experiments.bench_graphs --old OLD.onnx --new NEW.onnx [--backend onnxruntime] [--threads 2]
        [--synthetic 3] [--data KITTI_DIR --frames 100] [--rounds 4] [--json OUT]

- outputs: every output of the two graphs on every input (the demo pair, ``--synthetic`` rendered
  1242x375 pairs and the first ``--frames`` left/right pairs of ``--data``): same shapes, largest
  absolute difference per output (0 means bit for bit equal);
- speed: network wall and CPU p50 of each graph on ``--backend``, the two alternating on the same
  inputs (which goes first alternates too);
- profile (onnxruntime only): the share of node time per operator type of each graph, from
  onnxruntime's own profiler over the same inputs.
"""

from __future__ import annotations

from bench import common  # noqa: I001 - first: pins the BLAS threads before numpy loads

common.pin_threads(common.threads_from_argv())

import argparse  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402


def load_inputs(policy, pairs: list[common.Pair], data: str | None, frames: int) -> list[dict]:
    from geometry.kitti.dataset import KittiFolder, read_rgb

    feeds = [{"left": policy.to_tensor(read_rgb(p.left_path)), "right": policy.to_tensor(read_rgb(p.right_path))}
             for p in pairs]
    if data and frames:
        folder = KittiFolder(data)
        for fid in folder.split_ids()[:frames]:
            feeds.append({"left": policy.to_tensor(folder.read_left(fid)),
                          "right": policy.to_tensor(folder.read_right(fid))})
    return feeds


def compare_outputs(old, new, feeds: list[dict]) -> dict:
    names = list(old.output_names)
    diff = {n: 0.0 for n in names}
    same_shapes = True
    for feed in feeds:
        for n, a, b in zip(names, old.backend.run(feed, names), new.backend.run(feed, names)):
            if a.shape != b.shape:
                same_shapes = False
            elif a.size:
                diff[n] = max(diff[n], float(np.nanmax(np.abs(a.astype(np.float64) - b))))
    return {"inputs": len(feeds), "same_shapes": same_shapes, "max_abs_diff": diff}


def time_networks(detectors: dict, feeds: list[dict], rounds: int) -> dict:
    names = list(detectors)
    for d in detectors.values():
        d.run_network(feeds[0]["left"], feeds[0]["right"])  # warm-up
    wall = {n: [] for n in names}
    cpu = {n: [] for n in names}
    for r in range(rounds):
        for j, f in enumerate(feeds):
            order = names if (r + j) % 2 == 0 else names[::-1]
            for n in order:
                w0, c0 = time.perf_counter(), time.process_time()
                detectors[n].run_network(f["left"], f["right"])
                wall[n].append((time.perf_counter() - w0) * 1e3)
                cpu[n].append((time.process_time() - c0) * 1e3)
    return {n: {"runs": len(wall[n]), "wall_p50_ms": float(np.median(wall[n])), "cpu_p50_ms": float(np.median(cpu[n]))}
            for n in names}


def op_profile(model: Path, threads: int, feeds: list[dict]) -> dict[str, float]:
    """Share of node time per operator type (onnxruntime's profiler, one pass over ``feeds`` after a
    warm-up pass), in percent."""
    from bench.bench_efficiency import profile_network

    return {r["op"]: 100.0 * r["share"] for r in profile_network(model, feeds, threads, runs=1)["by_op_type"]}


def markdown(res: dict) -> str:
    t = res["timing"]
    L = [f"`{res['old']}` against `{res['new']}` on `{res['backend']}`, {res['threads']} threads; load average "
         f"{res['load_start']} at the start, {res['load_end']} at the end.", "",
         f"Outputs over {res['outputs']['inputs']} inputs: same shapes {res['outputs']['same_shapes']}; largest "
         "absolute difference " + ", ".join(f"{k} {v:.3g}" for k, v in res["outputs"]["max_abs_diff"].items()) + ".", "",
         "| graph | runs | network wall p50 ms | network CPU p50 ms | wall speed-up | CPU speed-up |", "|---|---|---|---|---|---|"]
    for n in ("old", "new"):
        L.append(f"| {n} | {t[n]['runs']} | {t[n]['wall_p50_ms']:.1f} | {t[n]['cpu_p50_ms']:.1f} | "
                 f"{t['old']['wall_p50_ms'] / t[n]['wall_p50_ms']:.2f}x | {t['old']['cpu_p50_ms'] / t[n]['cpu_p50_ms']:.2f}x |")
    if res.get("profile"):
        ops = list(dict.fromkeys(list(res["profile"]["old"])[:8] + list(res["profile"]["new"])[:8]))
        L += ["", "| operator (share of node time) | old | new |", "|---|---|---|"]
        L += [f"| {op} | {res['profile']['old'].get(op, 0):.1f} % | {res['profile']['new'].get(op, 0):.1f} % |" for op in ops]
    return "\n".join(L)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--old", required=True)
    p.add_argument("--new", required=True)
    p.add_argument("--backend", default="onnxruntime")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--synthetic", type=int, default=3)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--data", default=None, help="KITTI-layout folder: its first --frames pairs join the output check")
    p.add_argument("--frames", type=int, default=0)
    p.add_argument("--rounds", type=int, default=4)
    p.add_argument("--json", default=None)
    args = p.parse_args(argv)
    from service.inference.detector import Detector

    pairs = [common.demo_pair()] + (common.synthetic_pairs(args.synthetic, args.seed) if args.synthetic else [])
    load_start = common.load_average()
    detectors = {n: Detector(path, intra_op_threads=args.threads, backend=args.backend)
                 for n, path in (("old", args.old), ("new", args.new))}
    feeds = load_inputs(detectors["old"].info.input_policy, pairs, args.data, args.frames)
    timing_feeds = feeds[:len(pairs)]  # the demo and synthetic pairs; the --data frames only join the output check
    res = {"old": args.old, "new": args.new, "backend": args.backend, "threads": args.threads,
           "outputs": compare_outputs(detectors["old"], detectors["new"], feeds),
           "timing": time_networks(detectors, timing_feeds, args.rounds), "load_start": load_start}
    if args.backend == "onnxruntime":
        res["profile"] = {n: op_profile(Path(path), args.threads, timing_feeds)
                          for n, path in (("old", args.old), ("new", args.new))}
    res["load_end"] = common.load_average()
    res["machine"] = common.machine_record(args.threads)
    print(markdown(res))
    if args.json:
        common.write_json(Path(args.json), res)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
