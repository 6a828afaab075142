"""Throughput of ``ray-serve`` with 1 and 2 replicas (docs/SCALING.md); needs the ``ray`` extra.

One local Ray cluster; the application is redeployed with 1 and with 2 replicas (1 onnxruntime
thread each) in alternation, ``--rounds`` times, and each deployment answers ``--requests`` /detect
calls of the demo pair from ``--clients`` concurrent clients on 127.0.0.1. The queue is deep enough
that nothing is refused: the figure is completed requests per second. Alternating the variants inside
one run is what makes the ratio mean something on a machine shared with other jobs.

    python -m bench.experiments.bench_ray [--rounds 2] [--requests 16] [--clients 4] [--json OUT]
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import statistics
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _measure(url: str, files: dict, requests: int, clients: int) -> dict:
    import httpx

    def one(_):
        with httpx.Client(timeout=300) as c:
            return c.post(url + "/detect", files=files).status_code

    with ThreadPoolExecutor(clients) as pool:  # warm-up: one request per client
        list(pool.map(one, range(clients)))
        t0 = time.perf_counter()
        codes = list(pool.map(one, range(requests)))
        wall = time.perf_counter() - t0
    return {"ok": codes.count(200), "other": len(codes) - codes.count(200), "wall_s": round(wall, 2),
            "req_per_s": round(codes.count(200) / wall, 3)}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--rounds", type=int, default=2)
    p.add_argument("--requests", type=int, default=16)
    p.add_argument("--clients", type=int, default=4)
    p.add_argument("--json", help="write the figures here")
    args = p.parse_args()

    import ray
    from ray import serve

    from service.ray_serve import APP_NAME, RayServeOptions, build_application
    from service.settings import ServiceSettings, default_model_path, demo_dir

    d = demo_dir()
    files = {"left": ("left.png", (d / "left.png").read_bytes(), "image/png"),
             "right": ("right.png", (d / "right.png").read_bytes(), "image/png"),
             "calib": ("calib.txt", (d / "calib.txt").read_bytes(), "text/plain")}
    settings = ServiceSettings(model=default_model_path(), threads=1, max_concurrent=1, max_queue=64)
    port = _free_port()
    ray.init(address="local", include_dashboard=False, object_store_memory=256 * 1024 * 1024,
             logging_level="WARNING")
    runs: list[dict] = []
    try:
        serve.start(http_options={"host": "127.0.0.1", "port": port})
        for rnd in range(args.rounds):
            for replicas in (1, 2):
                serve.run(build_application(settings, RayServeOptions(replicas=replicas, max_queued_requests=64)),
                          name=APP_NAME, route_prefix="/")
                res = {"round": rnd, "replicas": replicas, "load_avg_1m": os.getloadavg()[0],
                       **_measure(f"http://127.0.0.1:{port}", files, args.requests, args.clients)}
                print(json.dumps(res), flush=True)
                runs.append(res)
    finally:
        serve.shutdown()
        ray.shutdown()
    summary = {}
    for replicas in (1, 2):
        rates = [r["req_per_s"] for r in runs if r["replicas"] == replicas]
        summary[replicas] = statistics.median(rates)
    ratios = [b["req_per_s"] / a["req_per_s"] for a, b in zip(runs[::2], runs[1::2])]
    out = {"cpus": os.cpu_count(), "clients": args.clients, "requests": args.requests, "runs": runs,
           "median_req_per_s": summary, "ratio_2_over_1_per_round": [round(r, 2) for r in ratios]}
    print(json.dumps({k: out[k] for k in ("cpus", "median_req_per_s", "ratio_2_over_1_per_round")}))
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
