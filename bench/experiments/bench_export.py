"""`stereo-rcnn export` per preset: export time, file size, onnxruntime against PyTorch latency on
the same pair, and the int8 graph's size, latency and (with a trained model) AP change.

For each preset: a checkpoint (``--checkpoint PRESET=CKPT``; default random weights of the preset
as the code defines it now, fine for timing) is exported afresh with :func:`export.onnx_export.export_checkpoint`
(timed: torch.export + ONNX conversion + metadata), then PyTorch (eval, no_grad) and onnxruntime
(``intra_op_num_threads=T``) run the same network input (the demo pair resized and padded per the
preset) alternately, ``--repeats`` times each after one warm-up. With ``--int8`` the graph is also
quantised (Conv only, QDQ; calibrated on synthetic frames other than the timed pair) and timed the
same way. With ``--ap-data DIR`` and a trained checkpoint, ``stereo-rcnn predict --model`` and
``stereo-rcnn evaluate`` run on that folder's val split for the float32 and the int8 graph and the
AP difference is reported.

    python -m bench.experiments.bench_export [--presets tiny lite paper] [--repeats 5] [--threads 2] [--int8]
        [--checkpoint lite=CKPT] [--ap-data DIR [--ap-split val] [--ap-frames N]]
        [--calibration-data DIR] [--json OUT]
"""

from __future__ import annotations

from bench import common  # noqa: I001 - first: pins the BLAS threads before numpy loads

common.pin_threads(common.threads_from_argv())

import argparse  # noqa: E402
import json  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

from tqdm import tqdm  # noqa: E402


def _time_ms(fn, repeats: int) -> list[float]:
    out = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        out.append((time.perf_counter() - t0) * 1e3)
    return out


def _alternate(fns: dict, repeats: int) -> dict[str, list[float]]:
    """Run each callable once (warm-up), then round-robin ``repeats`` times: load hits all alike."""
    for fn in fns.values():
        fn()
    times: dict[str, list[float]] = {k: [] for k in fns}
    for _ in range(repeats):
        for name, fn in fns.items():
            times[name] += _time_ms(fn, 1)
    return times


def _ap_split(data: Path, split: str, frames: int | None, work: Path) -> Path:
    """A list file of the evaluated frames: the split's ids (or every labelled frame), the first N."""
    from geometry.kitti.dataset import KittiFolder

    folder = KittiFolder(data)
    try:
        ids = folder.split_ids(split)
    except ValueError:  # no ImageSets yet: every frame of the folder
        ids = folder.split_ids(None)
    ids = ids[:frames] if frames else ids
    path = work / "ap_split.txt"
    path.write_text("".join(f"{i}\n" for i in ids))
    return path


def _ap(model: Path, data: Path, split_file: Path, work: Path) -> dict:
    """Car R40 AP of one graph through the user-facing predict + evaluate commands."""
    pred, metrics = work / f"pred_{model.stem}", work / f"metrics_{model.stem}.json"
    env_cmd = [sys.executable, "-m", "stereo_rcnn"]
    subprocess.run(env_cmd + ["predict", "--model", str(model), "--data", str(data), "--split", str(split_file),
                              "--out", str(pred)], check=True, cwd=common.REPO)
    subprocess.run(env_cmd + ["evaluate", "--gt", str(data), "--split", str(split_file), "--pred", str(pred),
                              "--json", str(metrics)], check=True, cwd=common.REPO)
    r40 = json.loads(metrics.read_text())["Car"]["R40"]
    return {k: r40[k] for k in ("2d@0.7", "bev@0.5", "3d@0.5", "3d@0.7") if k in r40}


def _random_checkpoint(preset: str, work: Path) -> Path:
    """A checkpoint of the preset as the code defines it now (seed 0 weights). Not the cached one
    of bench/common.py: that keeps the config it was made with, and presets change."""
    import torch

    from model.config import config_to_dict, get_preset
    from model.stereo_rcnn import build_model

    torch.manual_seed(0)
    cfg = get_preset(preset)
    path = work / f"{preset}_random.pt"
    torch.save({"model": build_model(cfg).state_dict(), "config": config_to_dict(cfg), "optimizer": None,
                "epoch": 0, "step": 0, "uncertainty": {}, "metrics": {}}, path)
    return path


def bench_preset(preset: str, checkpoint: Path, args, work: Path) -> dict:
    import numpy as np
    import torch

    from export.onnx_export import export_checkpoint
    from export.parity import make_session, network_inputs, run_onnx, run_torch
    from geometry.kitti.dataset import read_rgb

    torch.set_num_threads(args.threads)
    out = work / f"{preset}.onnx"
    t0 = time.perf_counter()
    record, model, cfg = export_checkpoint(checkpoint, out, name=f"bench-{preset}", version="bench")
    export_s = time.perf_counter() - t0
    pair = common.demo_pair()
    left, right = network_inputs(read_rgb(pair.left_path), read_rgb(pair.right_path), cfg)
    session = make_session(out, args.threads)
    fns = {"torch": lambda: run_torch(model, left, right), "onnxruntime": lambda: run_onnx(session, left, right)}
    result = {"preset": preset, "checkpoint": str(checkpoint), "export_s": export_s, "fp32_bytes": record["bytes"],
              "params": int(sum(p.numel() for p in model.parameters())),
              "input_hw": [int(left.shape[2]), int(left.shape[3])], "pair": pair.name,
              "detections": {"torch": len(run_torch(model, left, right)),
                             "onnxruntime": len(run_onnx(session, left, right))}}
    if args.int8 and preset in args.int8_presets:
        from export.quantize import calibration_pairs, quantize_int8

        calib_data = Path(args.calibration_data) if args.calibration_data else common.synthetic_dataset(8, seed=1)
        t0 = time.perf_counter()
        q = quantize_int8(out, work / f"{preset}.int8.onnx", calibration_pairs(calib_data, cfg, args.calibration_count))
        result["int8_quantize_s"] = time.perf_counter() - t0
        result["int8_bytes"] = q["bytes"]
        session8 = make_session(q["path"], args.threads)
        fns["onnxruntime_int8"] = lambda: run_onnx(session8, left, right)
        result["detections"]["onnxruntime_int8"] = len(run_onnx(session8, left, right))
        if args.ap_data and preset in args.trained:
            ap_work = work / "ap"
            ap_work.mkdir(exist_ok=True)
            data = Path(args.ap_data)
            split_file = _ap_split(data, args.ap_split, args.ap_frames, ap_work)
            ap32 = _ap(out, data, split_file, ap_work)
            ap8 = _ap(Path(q["path"]), data, split_file, ap_work)
            result["ap_frames"] = len(split_file.read_text().split())
            result["ap_fp32"], result["ap_int8"] = ap32, ap8
            result["ap_change_int8_minus_fp32"] = {k: [float(b - a) for a, b in zip(ap32[k], ap8[k])] for k in ap32}
    times = _alternate(fns, args.repeats)
    result["latency_ms"] = {k: common.percentiles(v) for k, v in times.items()}
    med = {k: float(np.median(v)) for k, v in times.items()}
    result["torch_over_onnxruntime"] = med["torch"] / med["onnxruntime"]
    if "onnxruntime_int8" in med:
        result["fp32_over_int8"] = med["onnxruntime"] / med["onnxruntime_int8"]
    return result


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--presets", nargs="+", default=["tiny", "lite", "paper"])
    p.add_argument("--checkpoint", action="append", default=[], help="PRESET=CKPT (a trained checkpoint)")
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--int8", action="store_true", help="also quantise and time the int8 graph")
    # paper's calibration keeps every Conv activation of every calibration pair in memory
    # (tens of GB at 2016x608): off unless asked for
    p.add_argument("--int8-presets", nargs="+", default=["tiny", "lite"], help="presets to quantise (default tiny lite)")
    p.add_argument("--calibration-count", type=int, default=8)
    p.add_argument("--ap-data", default=None, help="KITTI-layout folder with labels: AP fp32 vs int8 (trained only)")
    p.add_argument("--ap-split", default="val", help="split of --ap-data to evaluate (default val)")
    p.add_argument("--ap-frames", type=int, default=None, help="evaluate the first N frames of the split only")
    p.add_argument("--calibration-data", default=None,
                   help="KITTI-layout folder to calibrate int8 on (default: synthetic frames)")
    p.add_argument("--json", default=None)
    args = p.parse_args()
    given = dict(item.split("=", 1) for item in args.checkpoint)
    args.trained = set(given)
    results = []
    with tempfile.TemporaryDirectory(prefix="bench_export_") as tmp:
        for preset in tqdm(args.presets, desc="bench export", unit="preset"):
            work = Path(tmp) / preset
            work.mkdir()
            ckpt = Path(given[preset]) if preset in given else _random_checkpoint(preset, work)
            results.append(bench_preset(preset, ckpt, args, work))
            _print(results[-1])
            if args.json:  # after each preset, so a late failure keeps the earlier numbers
                common.write_json(Path(args.json), {"machine": common.machine_record(args.threads),
                                                    "results": results})
    return 0


def _print(r: dict) -> None:
    """One summary line per preset."""
    lat = r["latency_ms"]
    line = (f"{r['preset']:>5}: export {r['export_s']:.1f} s, {r['fp32_bytes'] / 1e6:.1f} MB fp32, input "
            f"{r['input_hw'][1]}x{r['input_hw'][0]}; median torch {lat['torch']['p50']:.0f} ms, "
            f"onnxruntime {lat['onnxruntime']['p50']:.0f} ms (torch/ort {r['torch_over_onnxruntime']:.2f})")
    if "int8_bytes" in r:
        line += (f"; int8 {r['int8_bytes'] / 1e6:.1f} MB, {lat['onnxruntime_int8']['p50']:.0f} ms "
                 f"(fp32/int8 {r['fp32_over_int8']:.2f})")
    if "ap_change_int8_minus_fp32" in r:
        line += f"; AP change int8-fp32 {r['ap_change_int8_minus_fp32']}"
    print(line, flush=True)


if __name__ == "__main__":
    raise SystemExit(main())
