"""Training speed: one ``lite`` training step (batch 1, 1242x375 synthetic frames), variants alternated.

Each variant runs in its own worker process (``--threads`` torch threads each) that holds a model,
its optimizer and a data loader; the driver asks the workers for one step in turn, round after
round, so that the machine's load (a shared 2-core machine) falls on every variant alike. A
step is what ``stereo-rcnn train`` does per iteration: the next batch from the ``DataLoader``
(decode, resize, flip, targets), forward, losses, backward, optimizer step.

Variants:

- ``base-fp32``: the training step of another revision of this repository (``--baseline REV``,
  default the last revision before the training speed-ups), exported with ``git archive`` into build/bench/;
- ``fp32``, ``bf16``: this tree's :func:`model.training.train.train_step` at each ``--precision`` (with the
  model ``channels_last`` as ``train`` holds it).

Reports the median and p95 step time per variant, it/s and the ratio of the medians against
``base-fp32`` (and ``bf16`` against ``fp32``), for the wall clock and for the worker's process
CPU time: on a machine loaded beyond its cores the wall clock mostly measures the waiting, the CPU
time what a step costs (one thread: it is the step's compute).

    python -m bench.experiments.bench_train [--rounds 12] [--warmup 3] [--threads 1] [--baseline REV]
        [--variants base-fp32 fp32 bf16] [--frames 4] [--json OUT]
"""

from __future__ import annotations

from bench import common  # noqa: I001 - first: pins the BLAS threads before numpy loads

if __name__ == "__main__":  # imported: the importer pins
    common.pin_threads(common.threads_from_argv(default=1))

import argparse  # noqa: E402
import json  # noqa: E402
import os  # noqa: E402
import shutil  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

VARIANTS = ("base-fp32", "fp32", "bf16")
# the last revision before bf16 training, the blocked NMS and channels_last: "today's fp32 step"
BASELINE = "0fa3d49"


# ---------------------------------------------------------------------------------------------
# worker: one model, one optimizer, one loader; "step" on stdin -> {"ms": ...} on stdout

def _worker(tree: str, data: str, precision: str, threads: int, seed: int) -> None:
    # the variant's tree comes first on the worker's path (its cwd and PYTHONPATH, see _Worker)
    import torch

    torch.set_num_threads(threads)
    from model.config import get_preset
    from model.data.kitti import Collate, StereoKittiDataset
    from model.losses import LOSS_NAMES, UncertaintyWeighting
    from model.stereo_rcnn import build_model
    from model.training import train as train_mod

    if not Path(train_mod.__file__).resolve().is_relative_to(Path(tree).resolve()):
        raise RuntimeError(f"worker imported {train_mod.__file__}, not the tree {tree}")

    cfg = get_preset("lite")
    torch.manual_seed(seed)
    dataset = StereoKittiDataset(data, "val", cfg, train=True, seed=seed)
    loader = torch.utils.data.DataLoader(dataset, batch_size=1, shuffle=True, collate_fn=Collate(cfg.pad_multiple),
                                         generator=torch.Generator().manual_seed(seed))
    model = build_model(cfg).train()
    uncertainty = UncertaintyWeighting(LOSS_NAMES)
    opt = train_mod.make_optimizer(cfg, model, uncertainty)
    gen = torch.Generator().manual_seed(seed)
    new_api = hasattr(train_mod, "TrainingObjective")
    if new_api:  # what train() does before its loop
        model.to(memory_format=torch.channels_last)
        if precision != "fp32":
            train_mod.fp32_head_outputs(model)
        objective = train_mod.TrainingObjective(model, uncertainty, precision)
        opt = train_mod.make_optimizer(cfg, model, uncertainty)

    def batches():
        while True:
            yield from loader

    it = batches()

    def step() -> tuple[float, float]:
        t0, c0 = time.perf_counter(), time.process_time()
        left, right, targets, _ = next(it)
        if new_api:
            train_mod.train_step(objective, opt, left, right, targets, gen, grad_clip=cfg.grad_clip,
                                 clip_params=model.parameters())
        else:  # the loop body of a revision before train_step existed (fp32 only)
            _, losses = model(left, right, targets, gen)
            total, _ = uncertainty(losses)
            opt.zero_grad(set_to_none=True)
            total.backward()
            torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip)
            opt.step()
        return (time.perf_counter() - t0) * 1e3, (time.process_time() - c0) * 1e3

    print(json.dumps({"ready": True, "objective": new_api}), flush=True)
    for line in sys.stdin:
        n = int(line.strip() or 1)
        done = [step() for _ in range(n)]
        print(json.dumps({"ms": [w for w, _ in done], "cpu_ms": [c for _, c in done]}), flush=True)


# ---------------------------------------------------------------------------------------------
# driver

def _baseline_tree(rev: str) -> Path:
    """``git archive REV`` of this repository under build/bench/ (cached by commit hash)."""
    sha = subprocess.run(["git", "rev-parse", rev], cwd=common.REPO, capture_output=True, text=True,
                         check=True).stdout.strip()
    root = common.CACHE / "trees" / sha[:12]
    if not (root / "model" / "train.py").is_file():
        if root.exists():
            shutil.rmtree(root)
        root.mkdir(parents=True)
        archive = subprocess.run(["git", "archive", sha, "model", "geometry"], cwd=common.REPO,
                                 capture_output=True, check=True).stdout
        subprocess.run(["tar", "-x", "-C", str(root)], input=archive, check=True)
    return root


class _Worker:
    def __init__(self, name: str, tree: Path, precision: str, data: Path, threads: int, seed: int) -> None:
        self.name = name
        # the tree first (model, geometry of the variant), this checkout after it (the bench package)
        env = {**os.environ, "PYTHONPATH": os.pathsep.join((str(tree), str(common.REPO))),
               "OMP_NUM_THREADS": str(threads)}
        code = ("from bench.experiments import bench_train; "
                f"bench_train._worker({str(tree)!r}, {str(data)!r}, {precision!r}, {threads}, {seed})")
        self.proc = subprocess.Popen([sys.executable, "-c", code], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                     env=env, text=True, cwd=str(tree))
        self.hello = self._read()

    def _read(self) -> dict:
        line = self.proc.stdout.readline()
        if not line:
            raise RuntimeError(f"worker {self.name} died (exit {self.proc.wait()})")
        return json.loads(line)

    def steps(self, n: int) -> tuple[list[float], list[float]]:
        """Wall and process-CPU milliseconds of ``n`` steps."""
        self.proc.stdin.write(f"{n}\n")
        self.proc.stdin.flush()
        reply = self._read()
        return reply["ms"], reply["cpu_ms"]

    def close(self) -> None:
        self.proc.stdin.close()
        self.proc.wait(timeout=60)


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--rounds", type=int, default=12, help="timed steps per variant (alternated)")
    ap.add_argument("--warmup", type=int, default=3, help="untimed steps per variant first")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--baseline", default=BASELINE, help=f"git revision of the base-fp32 variant (default {BASELINE})")
    ap.add_argument("--variants", nargs="+", choices=VARIANTS, default=list(VARIANTS))
    ap.add_argument("--frames", type=int, default=4, help="synthetic 1242x375 frames to cycle through")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args(argv)

    from tqdm import tqdm

    data = common.synthetic_dataset(args.frames, seed=3)
    machine = common.machine_record(args.threads)
    workers: dict[str, _Worker] = {}
    try:
        for name in args.variants:
            tree = _baseline_tree(args.baseline) if name.startswith("base-") else common.REPO
            workers[name] = _Worker(name, tree, name.split("-")[-1], data, args.threads, args.seed)
        for w in workers.values():
            w.steps(args.warmup)
        times: dict[str, list[float]] = {n: [] for n in workers}
        cpu: dict[str, list[float]] = {n: [] for n in workers}
        for _ in tqdm(range(args.rounds), desc="rounds", unit="round"):
            for name, w in workers.items():
                wall_ms, cpu_ms = w.steps(1)
                times[name] += wall_ms
                cpu[name] += cpu_ms
    finally:
        for w in workers.values():
            w.close()
    result = {"machine": machine, "load_average_end": common.load_average(), "rounds": args.rounds,
              "baseline": args.baseline, "variants": {}}
    for name, ms in times.items():
        p, c = common.percentiles(ms), common.percentiles(cpu[name])
        result["variants"][name] = {**p, "it_per_s": 1e3 / p["p50"], "cpu_p50": c["p50"],
                                    "cpu_it_per_s": 1e3 / c["p50"], "ms": [round(x, 1) for x in ms],
                                    "cpu_ms": [round(x, 1) for x in cpu[name]]}
    ratios = {}
    for key, label in (("p50", "wall"), ("cpu_p50", "cpu")):
        med = {n: v[key] for n, v in result["variants"].items()}
        if "base-fp32" in med:
            ratios.update({f"{n} vs base-fp32 ({label})": med["base-fp32"] / med[n] for n in med if n != "base-fp32"})
        if "fp32" in med and "bf16" in med:
            ratios[f"bf16 vs fp32 ({label})"] = med["fp32"] / med["bf16"]
    result["speedup"] = ratios
    print(f"load average {machine['load_average']} -> {result['load_average_end']}, {args.threads} thread(s), "
          f"{args.rounds} alternated rounds")
    for name, v in result["variants"].items():
        print(f"  {name:10s} wall median {v['p50']:7.1f} ms (p95 {v['p95']:7.1f}) {v['it_per_s']:.2f} it/s; "
              f"CPU median {v['cpu_p50']:7.1f} ms {v['cpu_it_per_s']:.2f} it/s")
    for k, r in ratios.items():
        print(f"  speed-up {k}: {r:.2f}x")
    if args.json is not None:
        common.write_json(args.json, result)
    return result


if __name__ == "__main__":
    main()
