"""Time the geometry after the network (estimator, alignment, rectify, width/length refit), per object.

Usage::

    OMP_NUM_THREADS=1 .venv/bin/python -m bench.bench_geometry [--data DIR] [--frames 20] [--repeats 5]

Measurements come from the ground truth as in ``stereo-rcnn oracle`` (0.5 px noise, alignment
started 3 m off). With ``--data`` the frames are read from a KITTI-layout folder with labels;
without, frames are rendered by the synthetic generator (geometry/synth/render.py, numpy only). Image
decoding is not timed. Prints per-stage milliseconds per frame and per object, wall-clock and
process CPU time (the CPU figure is the one that survives a machine shared with other jobs); the
target is <= 3 ms per object for all three stages together.
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")  # one core, before numpy starts its thread pool
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")

import argparse  # noqa: E402
import json  # noqa: E402
import time  # noqa: E402

import cv2  # noqa: E402
import numpy as np  # noqa: E402
from tqdm import tqdm  # noqa: E402

from geometry.pipeline.dimension_fit import DimensionFitOptions  # noqa: E402
from geometry.eval.oracle import oracle_measurements  # noqa: E402
from geometry.pipeline.objects3d import estimate_objects  # noqa: E402


def _frames(data: str | None, count: int, seed: int):
    """Yield (left, right, stereo, labels)."""
    if data:
        from geometry.kitti.dataset import KittiFolder

        folder = KittiFolder(data)
        for frame_id in folder.split_ids(None)[:count]:
            yield folder.read_left(frame_id), folder.read_right(frame_id), folder.calib(frame_id).stereo, \
                folder.labels(frame_id)
    else:
        from geometry.synth.render import render_frame
        from geometry.synth.settings import SynthSettings

        settings = SynthSettings()
        for i in range(count):
            frame = render_frame(np.random.default_rng([seed, i]), settings)
            yield frame.left, frame.right, frame.stereo, frame.labels


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", default=None, help="KITTI-layout folder with labels (default: render synthetic frames)")
    p.add_argument("--frames", type=int, default=20)
    p.add_argument("--repeats", type=int, default=5, help="timed runs per frame (the fastest is kept)")
    p.add_argument("--seed", type=int, default=3)
    p.add_argument("--json", default=None, help="write the figures to this JSON file")
    p.add_argument("--no-dimension-fit", action="store_true",
                   help="skip the width/length refit (pipeline stage 3b) to time the stages before it")
    args = p.parse_args()
    fit = DimensionFitOptions(enabled=not args.no_dimension_fit)
    cv2.setNumThreads(1)  # remap would otherwise use a thread pool
    rng = np.random.default_rng(args.seed)
    per_frame = []
    n_objects = 0
    frames = list(tqdm(_frames(args.data, args.frames, args.seed), total=args.frames, desc="frames", unit="frame"))
    for left, right, stereo, labels in tqdm(frames, desc="bench", unit="frame"):
        size = (left.shape[1], left.shape[0])
        dets, truth = oracle_measurements(labels, stereo, size, rng, noise_px=0.5)
        n = len(dets)
        if n == 0:
            continue
        z_start = truth["location"][:, 2] + 3.0 * rng.choice([-1.0, 1.0], n)
        estimate_objects(dets, stereo, left, right, z_start_m=z_start, dimension_fit=fit)  # warm-up
        runs = []
        for _ in range(args.repeats):
            t0, c0 = time.perf_counter(), time.process_time()
            objs = estimate_objects(dets, stereo, left, right, z_start_m=z_start, dimension_fit=fit)
            runs.append((1e3 * (time.perf_counter() - t0), objs.timing_ms["estimate"], objs.timing_ms["align"],
                         1e3 * (time.process_time() - c0)))
        # the fastest run: on a machine shared with other jobs the others measure the neighbours
        per_frame.append((n, *np.min(np.array(runs), axis=0)))
        n_objects += n
    if not per_frame:
        raise SystemExit("no Car passed the oracle filter in these frames")
    arr = np.array(per_frame)
    total, est, align, cpu = arr[:, 1].sum(), arr[:, 2].sum(), arr[:, 3].sum(), arr[:, 4].sum()
    result = {
        "frames": len(per_frame), "objects": int(n_objects), "objects_per_frame": n_objects / len(per_frame),
        "ms_per_frame": total / len(per_frame), "ms_per_object": total / n_objects,
        "cpu_ms_per_object": cpu / n_objects,
        "estimate_ms_per_object": est / n_objects, "align_and_rectify_ms_per_object": align / n_objects,
        "max_ms_per_object_in_a_frame": float(np.max(arr[:, 1] / arr[:, 0])),
        "omp_num_threads": os.environ.get("OMP_NUM_THREADS"), "dimension_fit": not args.no_dimension_fit,
    }
    print(f"{result['frames']} frames, {n_objects} objects ({result['objects_per_frame']:.1f} per frame), one core")
    print(f"  total   {result['ms_per_frame']:.2f} ms/frame  {result['ms_per_object']:.3f} ms/object wall, "
          f"{result['cpu_ms_per_object']:.3f} ms/object CPU (target <= 3)")
    print(f"  estimator {result['estimate_ms_per_object']:.3f} ms/object, alignment + rectify "
          f"{result['align_and_rectify_ms_per_object']:.3f} ms/object; worst frame "
          f"{result['max_ms_per_object_in_a_frame']:.3f} ms/object")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(result, fh, indent=2)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
