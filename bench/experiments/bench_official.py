"""The full-size ``official`` network (ResNet-101, 600 px) on this machine: export and seconds per
KITTI pair per serving backend, the exported graph against PyTorch, plus how far ONNX's own
RoiAlign is from the release's.

No copy of the released weights is reachable here, so the weights are random in the release's
layout (the same graph, shapes and operations the imported file gives; only the numbers differ;
detections of random weights are meaningless, their count is reported as is). Give
``--checkpoint`` the file ``stereo-rcnn import-official`` wrote (from the release, or from
``bench/experiments/official_release_file.py``) to measure that one; without it the random weights are
built here.

    python -m bench.experiments.bench_official [--checkpoint CKPT.pt] [--onnx /tmp/official_random.onnx] [--reuse]
        [--repeats 3] [--backends onnxruntime,openvino-fp32,openvino] [--torch] [--serve onnxruntime]
        [--json OUT] [--threads 2]

The ONNX file is about 420 MB: keep it out of the repository (default /tmp). Backends run in turn,
``--repeats`` rounds, alternating, after one warm-up each; the machine is shared, so read the
numbers beside the load average that the record holds. ``--torch`` also times the PyTorch forward
and runs ``export.parity.check_parity`` (what ``export --check`` runs) on the demo pair: the same
detections one to one in PyTorch and onnxruntime, and none in either with the class bias pushed
down. ``--serve`` starts ``stereo-rcnn serve`` per named backend and sends it one /detect of the
service's demo pair. ``rss_mb`` holds the process's resident memory after each step (current, and
the peak so far); each run records wall and process CPU seconds.
"""

from __future__ import annotations

from bench import common  # noqa: I001  (pins BLAS threads before numpy loads)

THREADS = common.threads_from_argv()
common.pin_threads(THREADS)

import argparse  # noqa: E402
import json  # noqa: E402
import time  # noqa: E402
from concurrent.futures import ThreadPoolExecutor  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
from tqdm import tqdm  # noqa: E402

DEMO = common.REPO / "tests" / "data" / "kitti_demo"


def demo_pair():
    """(frame id, left RGB, right RGB, RectifiedStereo) of the real KITTI frame in tests/data."""
    from geometry.kitti.dataset import KittiFolder

    folder = KittiFolder(DEMO.parent, subset=DEMO.name)  # image_2/, image_3/, calib/ at its root
    fid = folder.split_ids("all")[0]
    return fid, folder.read_left(fid), folder.read_right(fid), folder.calib(fid).stereo


def official_model(checkpoint: str | None):
    """(model, cfg): the imported checkpoint, or random release-layout weights (seed 0)."""
    if checkpoint:
        from model.checkpoint import load_checkpoint

        model, cfg, _ = load_checkpoint(checkpoint)
        return model, cfg
    from model.config import get_preset
    from model.official.importer import expected_shapes, random_release_state
    from model.official.network import OfficialStereoRCNN

    cfg = get_preset("official")
    model = OfficialStereoRCNN(cfg)
    model.load_state_dict(random_release_state(expected_shapes(cfg)))
    return model.eval(), cfg


def export_official(model, cfg, path: Path) -> dict:
    import torch

    from export.onnx_export import export_model

    torch.set_num_threads(THREADS)
    rec = export_model(model, cfg, path, name="stereo-rcnn-official-random", version="random-weights")
    return {"seconds": round(rec["seconds"], 1), "bytes": rec["bytes"]}


def rss_mb() -> dict:
    """Current and peak resident memory of this process (MB)."""
    import resource

    with open("/proc/self/statm") as f:
        current = int(f.read().split()[1]) * resource.getpagesize()
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024  # ru_maxrss is in KiB
    return {"current": round(current / 1e6), "peak": round(peak / 1e6)}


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


def serve_once(path: Path, backend: str) -> dict:
    """``stereo-rcnn serve --model path --backend backend`` in a subprocess: seconds until ready,
    one ``POST /detect`` of the service's demo pair (status, seconds, objects, the server's own
    timing), and the server's resident memory once ready and at its peak (VmRSS, VmHWM)."""
    import httpx

    demo = common.REPO / "service" / "demo"
    t0 = time.perf_counter()
    with common.Server(path, threads=THREADS, backend=backend, ready_timeout_s=1800.0) as server:
        ready_s = time.perf_counter() - t0
        ready_rss = _rss_mb(server.proc.pid, "VmRSS:")
        files = {name: (f"{name}{ext}", (demo / f"{name}{ext}").read_bytes())
                 for name, ext in (("left", ".png"), ("right", ".png"), ("calib", ".txt"))}
        t1 = time.perf_counter()
        # no deadline on the server side; the client's must outlast one full-size inference
        with ThreadPoolExecutor(1) as pool:
            pending = pool.submit(httpx.post, server.url + "/detect", files=files, timeout=1800.0)
            health = _probe_while(server.url + "/healthz", pending)
            response = pending.result()
        out = {"ready_s": round(ready_s, 1), "status": response.status_code,
               "detect_s": round(time.perf_counter() - t1, 2), "healthz_during_detect": health}
        body = response.json()
        if response.status_code == 200:
            out.update(objects=len(body["objects"]), dropped=len(body["dropped"]), timing_ms=body["timing_ms"])
        else:
            out["error"] = body
        out["server_rss_ready_mb"] = ready_rss
        out["server_peak_rss_mb"] = _rss_mb(server.proc.pid, "VmHWM:")
    return out


def _probe_while(url: str, pending) -> dict:
    """GET ``url`` once a second until ``pending`` is done: the health endpoint must keep
    answering while one long inference runs (the probes of docker/ and docker/k8s/ allow 2-5 s)."""
    import httpx

    codes, worst = [], 0.0
    while not pending.done():
        t0 = time.perf_counter()
        try:
            codes.append(httpx.get(url, timeout=5.0).status_code)
        except httpx.HTTPError:
            codes.append(None)
        worst = max(worst, time.perf_counter() - t0)
        time.sleep(1.0)
    return {"probes": len(codes), "ok": sum(c == 200 for c in codes), "max_s": round(worst, 3)}


def _rss_mb(pid: int, field: str) -> int:
    """VmRSS (now) or VmHWM (peak) of a process and its children, summed (MB)."""
    total = 0
    children = Path(f"/proc/{pid}/task/{pid}/children")
    for p in [pid] + [int(c) for c in (children.read_text().split() if children.exists() else [])]:
        try:
            for line in Path(f"/proc/{p}/status").read_text().splitlines():
                if line.startswith(field):
                    total += int(line.split()[1]) * 1024
        except OSError:
            pass
    return round(total / 1e6)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--checkpoint", default=None,
                   help="an imported official checkpoint (default: random release-layout weights built here)")
    p.add_argument("--onnx", default="/tmp/official_random.onnx")
    p.add_argument("--reuse", action="store_true", help="use --onnx as it is if it exists")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--backends", default="onnxruntime,openvino-fp32,openvino", help="'' for none")
    p.add_argument("--torch", action="store_true",
                   help="also time the PyTorch forward (model.predict.detect) and check onnxruntime against it")
    p.add_argument("--serve", default=None,
                   help="backends to start `stereo-rcnn serve` with, one /detect of the demo pair each")
    p.add_argument("--threads", type=int, default=THREADS)
    p.add_argument("--json", default=None)
    args = p.parse_args()

    from service.inference.detector import Detector

    record: dict = {"machine": common.machine_record(THREADS), "roi_align_vs_onnx": roi_align_gap(), "rss_mb": {}}
    path = Path(args.onnx)
    model = cfg = None
    if not (args.reuse and path.is_file()):
        model, cfg = official_model(args.checkpoint)
        record["export"] = export_official(model, cfg, path)
        record["rss_mb"]["export"] = rss_mb()
        print("export", record["export"], flush=True)
    record["onnx"] = {"path": str(path), "bytes": path.stat().st_size}
    fid, left, right, stereo = demo_pair()
    record["pair"] = {"frame": fid, "width": int(left.shape[1]), "height": int(left.shape[0])}
    detectors = {}
    for name in filter(None, args.backends.split(",")):
        try:
            detectors[name] = Detector(path, intra_op_threads=THREADS, backend=name)
        except Exception as exc:  # noqa: BLE001 - an unavailable backend is reported, not fatal
            record.setdefault("unavailable", {})[name] = str(exc).splitlines()[0][:200]
        record["rss_mb"][f"load {name}"] = rss_mb()
    times: dict[str, list] = {name: [] for name in detectors}
    counts = {}
    for name, det in tqdm(detectors.items(), desc="warm-up", unit="backend"):
        counts[name] = len(det.detect(left, right, stereo, align=False).detections)
        record["rss_mb"][f"warm-up {name}"] = rss_mb()
    for _ in tqdm(range(args.repeats), desc="rounds", unit="round"):
        for name, det in detectors.items():
            t0, c0 = time.perf_counter(), time.process_time()
            res = det.detect(left, right, stereo, align=False)
            # CPU seconds of every thread of this process: on a loaded machine the wall clock
            # measures the queue for the cores as much as the work
            times[name].append({"total_s": round(time.perf_counter() - t0, 2),
                                "network_s": round(res.timing_ms["network"] / 1e3, 2),
                                "cpu_s": round(time.process_time() - c0, 2)})
        print(json.dumps(times), flush=True)
    record["backends"] = {name: {"runs": t, "median_network_s": float(np.median([r["network_s"] for r in t])),
                                 "median_total_s": float(np.median([r["total_s"] for r in t])),
                                 "median_cpu_s": float(np.median([r["cpu_s"] for r in t])),
                                 "detections": counts[name],
                                 "precision": getattr(detectors[name].info.backend, "precision", None)}
                          for name, t in times.items()}
    detectors.clear()
    if args.torch:
        import torch

        from export.parity import check_parity, network_inputs
        from model.predict import detect

        if model is None:
            model, cfg = official_model(args.checkpoint)
        torch.set_num_threads(THREADS)
        runs = []
        for _ in tqdm(range(max(1, args.repeats - 1)), desc="torch", unit="run"):
            t0, c0 = time.perf_counter(), time.process_time()
            dets = detect(model, cfg, left, right, stereo.fx)
            runs.append({"total_s": round(time.perf_counter() - t0, 2), "cpu_s": round(time.process_time() - c0, 2)})
        record["torch"] = {"runs": runs, "detections": len(dets)}
        record["rss_mb"]["torch"] = rss_mb()
        # the served graph against PyTorch on the demo pair at its network size (1987x600 for
        # KITTI), and with the class bias pushed down (both must then find nothing)
        net_left, net_right = network_inputs(left, right, cfg, stereo.fx)
        report = check_parity(model, str(path), [(f"kitti_demo/{fid}", net_left, net_right)], threads=THREADS)
        record["torch_vs_onnxruntime"] = report.as_dict()
        print(report.summary(), flush=True)
    for name in (args.serve.split(",") if args.serve else []):
        record.setdefault("serve", {})[name] = serve_once(path, name)
        print("serve", name, record["serve"][name], flush=True)
    record["machine"]["load_average_end"] = common.load_average()
    print(json.dumps(record, indent=1))
    if args.json:
        Path(args.json).write_text(json.dumps(record, indent=1))
    return 0 if "torch_vs_onnxruntime" not in record or record["torch_vs_onnxruntime"]["ok"] else 1


if __name__ == "__main__":
    raise SystemExit(main())
