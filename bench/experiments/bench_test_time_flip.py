"""What test-time flip (docs/GEOMETRY.md 1d) costs per pair: ``Detector.detect`` with and without it.

The same decoded pairs (the demo pair and ``--synthetic`` 1242x375 synthetic pairs) go through two
detectors on the same model and backend, alternating plain and flipped calls so that both see the
same machine state; reported per mode: the p50 of the network stage (both passes with the flip)
and of the whole ``detect`` call (network, merge, geometry with alignment), and the ratios.

    python -m bench.experiments.bench_test_time_flip [--model M.onnx] [--backend onnxruntime] [--threads 2]
        [--synthetic 5] [--rounds 3] [--json OUT]
"""

from __future__ import annotations

from bench import common  # noqa: I001 - first: pins the BLAS threads before numpy loads

common.pin_threads(common.threads_from_argv())

import argparse  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
from tqdm import tqdm  # noqa: E402

from geometry.calib import read_calib  # noqa: E402
from service.inference.backends import DEFAULT_BACKEND  # noqa: E402
from service.inference.detector import Detector  # noqa: E402
from service.request.images import decode_pair, read_header  # noqa: E402


def _decoded(pair: common.Pair):
    lb, rb = pair.left_path.read_bytes(), pair.right_path.read_bytes()
    left, right = decode_pair(lb, read_header(lb, "left"), rb, read_header(rb, "right"))
    return left, right, read_calib(pair.calib_path).stereo


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--model", default=str(common.REPO / "service" / "models" / "default.onnx"))
    p.add_argument("--backend", default=DEFAULT_BACKEND)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--synthetic", type=int, default=5)
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--json", default=None)
    args = p.parse_args()
    pairs = [common.demo_pair(), *common.synthetic_pairs(args.synthetic)] if args.synthetic else [common.demo_pair()]
    frames = [_decoded(pair) for pair in pairs]
    detectors = {flip: Detector(args.model, intra_op_threads=args.threads, backend=args.backend, test_time_flip=flip)
                 for flip in (False, True)}
    for det in detectors.values():  # warm-up: first-call allocations and graph optimisation
        det.detect(*frames[0])
    network = {False: [], True: []}
    total = {False: [], True: []}
    for _ in tqdm(range(args.rounds), desc="rounds"):
        for left, right, stereo in frames:
            for flip, det in detectors.items():
                t0 = time.perf_counter()
                result = det.detect(left, right, stereo)
                total[flip].append((time.perf_counter() - t0) * 1e3)
                network[flip].append(result.timing_ms["network"])
    p50 = {(kind, flip): float(np.median(values[flip])) for kind, values in (("network", network), ("total", total))
           for flip in (False, True)}
    record = {"machine": common.machine_record(args.threads), "model": str(Path(args.model).name),
              "backend": args.backend, "pairs": len(frames), "rounds": args.rounds,
              "network_p50_ms": {"plain": p50["network", False], "flip": p50["network", True]},
              "detect_p50_ms": {"plain": p50["total", False], "flip": p50["total", True]},
              "network_ratio": p50["network", True] / p50["network", False],
              "detect_ratio": p50["total", True] / p50["total", False]}
    print(f"{len(frames)} pairs x {args.rounds} rounds, {args.backend}, {args.threads} threads (p50 ms):")
    print(f"  network  plain {p50['network', False]:7.1f}  flip {p50['network', True]:7.1f}  "
          f"x{record['network_ratio']:.2f}")
    print(f"  detect   plain {p50['total', False]:7.1f}  flip {p50['total', True]:7.1f}  "
          f"x{record['detect_ratio']:.2f}")
    if args.json:
        common.write_json(Path(args.json), record)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
