"""Throughput of the synthetic stereo renderer, single-threaded (target: >= 1 frame/s per core).

    python -m bench.bench_synth [--frames 20] [--image-scale 1] [--seed 7] [--json OUT.json]

Measures, per 1242x375 stereo frame: rendering (both views, labels, buffers) and the whole
``generate_dataset`` step (rendering plus writing the two PNGs, the label and the calib file).
numpy runs on one thread (OMP_NUM_THREADS=1 and friends are set before numpy is imported).
Reports wall-clock rates and rates per CPU-second of the process (``*_cpu_fps``): on a shared
machine the latter is the per-core throughput; the target is judged on it (and the load average
is recorded beside it).
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"

import argparse  # noqa: E402
import json  # noqa: E402
import platform  # noqa: E402
import statistics  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import cv2  # noqa: E402
import numpy as np  # noqa: E402
from tqdm import tqdm  # noqa: E402

from geometry.synth.dataset import generate_dataset  # noqa: E402
from geometry.synth.render import render_frame  # noqa: E402
from geometry.synth.settings import SynthSettings  # noqa: E402


def run(frames: int, image_scale: float, seed: int) -> dict:
    cv2.setNumThreads(1)
    settings = SynthSettings(image_scale=image_scale)
    render_frame(np.random.default_rng([seed, 10**6]), settings)  # warm-up
    render_s = []
    objects = 0
    cpu_start = time.process_time()
    for i in tqdm(range(frames), desc="render", unit="frame"):
        start = time.perf_counter()
        frame = render_frame(np.random.default_rng([seed, i]), settings)
        render_s.append(time.perf_counter() - start)
        objects += frame.scene.num_objects
    render_cpu_s = time.process_time() - cpu_start
    with tempfile.TemporaryDirectory() as tmp:
        start, cpu_start = time.perf_counter(), time.process_time()
        generate_dataset(Path(tmp) / "d", frames, seed, progress=True, settings=settings)
        dataset_s = time.perf_counter() - start
        dataset_cpu_s = time.process_time() - cpu_start
    return {
        "benchmark": "synth",
        "frames": frames,
        "image_size": [settings.width, settings.height],
        "threads": 1,
        "objects_per_frame": objects / frames,
        "render_ms_median": 1000 * statistics.median(render_s),
        "render_ms_mean": 1000 * statistics.fmean(render_s),
        "render_fps": frames / sum(render_s),
        "render_cpu_fps": frames / render_cpu_s,
        "dataset_s": dataset_s,
        "dataset_fps": frames / dataset_s,
        # frames per CPU-second of this process: per-core throughput even on a shared, loaded machine
        "dataset_cpu_fps": frames / dataset_cpu_s,
        "target_fps_per_core": 1.0,
        "meets_target": frames / dataset_cpu_s >= 1.0,
        "load_average_1min": os.getloadavg()[0],
        "cpu_count": os.cpu_count(),
        "python": platform.python_version(),
        "numpy": np.__version__,
        "machine": platform.machine(),
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--frames", type=int, default=20)
    p.add_argument("--image-scale", type=float, default=1.0)
    p.add_argument("--seed", type=int, default=7)
    p.add_argument("--json", help="also write the results here")
    args = p.parse_args(argv)
    if args.frames < 1:
        p.error("--frames must be >= 1")
    result = run(args.frames, args.image_scale, args.seed)
    for key, value in result.items():
        print(f"{key:18s} {value:.3f}" if isinstance(value, float) else f"{key:18s} {value}")
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
