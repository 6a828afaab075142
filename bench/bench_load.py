"""Load: N concurrent clients on 127.0.0.1 against real ``stereo-rcnn serve`` subprocesses.

Each server configuration (default: 1 worker x 2 onnxruntime threads, and 2 workers x 1 thread,
the same two cores either way) is started on a free loopback port with a small queue
(``--max-queue``, per worker), and for each client count N, N threads post the demo pair back to
back for ``--duration`` seconds (requests in flight at the deadline are waited for). A client that
gets 503 (the server is saturated: the bounded queue refuses instead of letting latency grow) waits
``--backoff`` seconds and tries again. Reported per (configuration, N): completed requests and
throughput, p50/p95/max latency of the 200s, the count of 503s and their latency (a refusal must
be fast), other errors. The servers are stopped at the end (process group, see common.Server).

    python -m bench.bench_load --model MODEL.onnx [--clients 1 4 12] [--duration 15] [--max-queue 2] [--json OUT]
"""

from __future__ import annotations

from bench import common  # noqa: I001 - first: pins the BLAS threads before numpy loads

if __name__ == "__main__":  # imported (run_all, tests): the importer pins
    common.pin_threads(common.threads_from_argv())

import argparse  # noqa: E402
import threading  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

from tqdm import tqdm  # noqa: E402

DEFAULT_CONFIGS = ((1, 2), (2, 1))  # (workers, onnxruntime threads per worker)


def _client_loop(url: str, data: tuple[bytes, bytes, bytes], deadline: float, backoff_s: float,
                 rows: list, lock: threading.Lock, bar) -> None:
    import httpx

    with httpx.Client(timeout=120.0) as client:
        while time.monotonic() < deadline:
            t0 = time.perf_counter()
            try:
                status = common.post_detect(client, url, data).status_code
            except httpx.HTTPError as exc:
                status = f"exception:{type(exc).__name__}"
            ms = (time.perf_counter() - t0) * 1e3
            with lock:
                rows.append((status, ms, time.monotonic()))
                bar.update(1)
            if status == 503:
                time.sleep(backoff_s)


def load_level(url: str, data: tuple[bytes, bytes, bytes], clients: int, duration_s: float, backoff_s: float,
               label: str) -> dict:
    rows: list = []
    lock = threading.Lock()
    load_before = common.load_average()
    start = time.monotonic()
    deadline = start + duration_s
    with tqdm(desc=label, unit="req") as bar:
        threads = [threading.Thread(target=_client_loop, args=(url, data, deadline, backoff_s, rows, lock, bar))
                   for _ in range(clients)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
    elapsed = time.monotonic() - start
    ok = [ms for s, ms, _ in rows if s == 200]
    busy = [ms for s, ms, _ in rows if s == 503]
    other = [s for s, _, _ in rows if s not in (200, 503)]
    return {"clients": clients, "duration_s": elapsed, "requests": len(rows), "ok": len(ok),
            "throughput_rps": len(ok) / elapsed, "latency_ms": common.percentiles(ok, (50, 95, 100)),
            "rejected_503": len(busy), "rejected_latency_ms": common.percentiles(busy, (50, 95)),
            "other_errors": len(other), "other_error_kinds": sorted({str(s) for s in other}),
            "load_average_before": load_before, "load_average_after": common.load_average()}


def run(model: Path, *, clients: list[int], duration_s: float, max_queue: int, backoff_s: float = 0.2,
        configs=DEFAULT_CONFIGS) -> dict:
    import httpx

    data = common.pair_bytes(common.demo_pair())
    results = []
    for workers, threads in configs:
        with common.Server(model, workers=workers, threads=threads, max_queue=max_queue) as server:
            with httpx.Client(timeout=300.0) as c:  # one warm-up per worker (round-robin is not guaranteed)
                for _ in range(workers):
                    common.post_detect(c, server.url, data)
            for n in clients:
                r = load_level(server.url, data, n, duration_s, backoff_s, f"load {workers}w x {threads}t, {n} clients")
                results.append({"workers": workers, "threads_per_worker": threads, "max_queue_per_worker": max_queue,
                                **r})
    return {"model": str(model), "configs": [list(c) for c in configs], "results": results}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--model", required=True)
    p.add_argument("--clients", type=int, nargs="+", default=[1, 4, 12])
    p.add_argument("--duration", type=float, default=15.0, help="seconds per client count")
    p.add_argument("--max-queue", type=int, default=2, help="the server's queue per worker (503 beyond it)")
    p.add_argument("--backoff", type=float, default=0.2, help="client pause after a 503, seconds")
    p.add_argument("--threads", type=int, default=2, help="total cores to use (1 worker x T, 2 workers x T/2)")
    p.add_argument("--json", type=Path)
    args = p.parse_args(argv)
    if max(args.clients) > 64 or args.duration > 120:
        p.error("bounded: at most 64 clients and 120 s per level")
    configs = ((1, args.threads), (2, max(1, args.threads // 2)))
    res = run(Path(args.model), clients=args.clients, duration_s=args.duration, max_queue=args.max_queue,
              backoff_s=args.backoff, configs=configs)
    for r in res["results"]:
        lat = r["latency_ms"]
        print(f"{r['workers']} worker(s) x {r['threads_per_worker']} thread(s), {r['clients']:2d} clients: "
              f"{r['throughput_rps']:.2f} req/s, p50 {lat['p50'] or 0:.0f} ms, p95 {lat['p95'] or 0:.0f} ms, "
              f"503: {r['rejected_503']}, other errors: {r['other_errors']}")
    if args.json:
        common.write_json(args.json, {"machine": common.machine_record(args.threads), "load": res})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
