"""The full-size ``official`` network (ResNet-101, 600 px) on this machine: export and seconds per
KITTI pair per serving backend, plus how far ONNX's own RoiAlign is from the release's.

No copy of the released weights is reachable here, so the graph is exported from random weights
in the release's layout (the same graph, shapes and operations the imported file gives; only the
numbers differ; detections of random weights are meaningless, their count is reported as is).

    python bench/bench_official.py [--onnx /tmp/official_random.onnx] [--reuse] [--repeats 3]
        [--backends onnxruntime,openvino-fp32,openvino] [--torch] [--json OUT] [--threads 2]

The ONNX file is about 420 MB: keep it out of the repository (default /tmp). Backends run in turn,
``--repeats`` rounds, alternating, after one warm-up each; the machine is shared, so read the
numbers beside the load average that the record holds.
"""

from __future__ import annotations

import common  # noqa: I001  (pins BLAS threads before numpy loads)

THREADS = common.threads_from_argv()
common.pin_threads(THREADS)

import argparse  # noqa: E402
import json  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

DEMO = common.REPO / "tests" / "data" / "kitti_demo"
def export_random(path: Path) -> tuple[dict, object, object]:
    import torch

    from export.onnx_export import export_model
    from model.config import get_preset
    from model.official.importer import expected_shapes, random_release_state
    from model.official.network import OfficialStereoRCNN

    cfg = get_preset("official")
    model = OfficialStereoRCNN(cfg)
    model.load_state_dict(random_release_state(expected_shapes(cfg)))
    torch.set_num_threads(THREADS)
    rec = export_model(model, cfg, path, name="stereo-rcnn-official-random", version="random-weights")
    return {"seconds": round(rec["seconds"], 1), "bytes": rec["bytes"]}, model, cfg


def roi_align_gap(seed: int = 0) -> dict:
    """The release's RoIAlign against ONNX RoiAlign (opset 16+ semantics, model.ops.roi_align) on
    P3-sized features and KITTI-sized boxes: mean and max |difference| / mean |value|. The
    features are smooth (random values on a 4x coarser grid, bilinearly upsampled), as feature
    maps are; on white noise any sub-pixel shift would decorrelate the samples completely."""
    import torch

    from model.official.ops import release_roi_align
    from model.ops import roi_align

    g = torch.Generator().manual_seed(seed)
    coarse = torch.randn(1, 64, 19, 63, generator=g)
    feat = torch.nn.functional.interpolate(coarse, size=(75, 249), mode="bilinear", align_corners=False)
    xy = torch.rand(200, 2, generator=g) * torch.tensor([1800.0, 500.0])
    wh = torch.rand(200, 2, generator=g) * 250 + 20
    boxes = torch.cat([xy, xy + wh], 1)
    scale = 75 / 600
    ours = release_roi_align(feat[0], boxes, 7, scale)
    rois = torch.cat([torch.zeros(200, 1), boxes], 1)
    out = {}
    for aligned in (True, False):
        onnx_like = roi_align(feat, rois, 7, scale, 2, aligned)
        d = (ours - onnx_like).abs()
        out[f"aligned={aligned}"] = {"mean_rel": round(float(d.mean() / ours.abs().mean()), 3),
                                     "max_rel": round(float(d.max() / ours.abs().mean()), 3)}
    return out


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--onnx", default="/tmp/official_random.onnx")
    p.add_argument("--reuse", action="store_true", help="use --onnx as it is if it exists")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--backends", default="onnxruntime,openvino-fp32,openvino")
    p.add_argument("--torch", action="store_true", help="also time the PyTorch forward (model.predict.detect)")
    p.add_argument("--threads", type=int, default=THREADS)
    p.add_argument("--json", default=None)
    args = p.parse_args()

    from geometry.dataset import KittiFolder
    from service.detector import Detector

    record: dict = {"machine": common.machine_record(THREADS), "roi_align_vs_onnx": roi_align_gap()}
    path = Path(args.onnx)
    model = cfg = None
    if not (args.reuse and path.is_file()):
        record["export"], model, cfg = export_random(path)
        print("export", record["export"], flush=True)
    folder = KittiFolder(DEMO)
    fid = folder.split_ids("all")[0]
    left, right, stereo = folder.read_left(fid), folder.read_right(fid), folder.calib(fid).stereo
    record["pair"] = {"frame": fid, "width": int(left.shape[1]), "height": int(left.shape[0])}
    detectors = {}
    for name in args.backends.split(","):
        try:
            detectors[name] = Detector(path, intra_op_threads=THREADS, backend=name)
        except Exception as exc:  # noqa: BLE001 - an unavailable backend is reported, not fatal
            record.setdefault("unavailable", {})[name] = str(exc).splitlines()[0][:200]
    times: dict[str, list] = {name: [] for name in detectors}
    counts = {}
    for name, det in detectors.items():  # warm-up
        counts[name] = len(det.detect(left, right, stereo, align=False).detections)
    for _ in range(args.repeats):
        for name, det in detectors.items():
            t0 = time.perf_counter()
            res = det.detect(left, right, stereo, align=False)
            times[name].append({"total_s": round(time.perf_counter() - t0, 2),
                                "network_s": round(res.timing_ms["network"] / 1e3, 2)})
        print(json.dumps(times), flush=True)
    record["backends"] = {name: {"runs": t, "median_network_s": float(np.median([r["network_s"] for r in t])),
                                 "detections": counts[name],
                                 "precision": getattr(detectors[name].info.backend, "precision", None)}
                          for name, t in times.items()}
    if args.torch:
        import torch

        from model.predict import detect

        if model is None:
            from model.config import get_preset
            from model.official.importer import expected_shapes, random_release_state
            from model.official.network import OfficialStereoRCNN

            cfg = get_preset("official")
            model = OfficialStereoRCNN(cfg)
            model.load_state_dict(random_release_state(expected_shapes(cfg)))
        torch.set_num_threads(THREADS)
        model.eval()
        runs = []
        for _ in range(max(1, args.repeats - 1)):
            t0 = time.perf_counter()
            dets = detect(model, cfg, left, right)
            runs.append(round(time.perf_counter() - t0, 2))
        record["torch"] = {"runs_s": runs, "detections": len(dets)}
        if "onnxruntime" in detectors:
            ort = detectors["onnxruntime"].detect(left, right, stereo, align=False).detections
            n = min(len(ort), len(dets))
            record["torch_vs_onnxruntime"] = {
                "detections": [len(dets), len(ort)],
                "max_box_diff_px": float(np.abs(ort.boxes_left[:n] - dets.boxes_left[:n]).max()) if n else 0.0,
                "max_score_diff": float(np.abs(ort.scores[:n] - dets.scores[:n]).max()) if n else 0.0}
    record["machine"]["load_average_end"] = common.load_average()
    print(json.dumps(record, indent=1))
    if args.json:
        Path(args.json).write_text(json.dumps(record, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
