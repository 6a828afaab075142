"""Soak: mixed valid and hostile traffic from 4 clients against a real ``stereo-rcnn serve`` on 127.0.0.1.

For ``--duration`` seconds (default 600) each client thread draws a request from a weighted mix:
valid pairs (PNG, JPEG, intrinsics fields, a 3x upscaled 3726x1125 pair, a calib with a byte order
mark and blank lines) and hostile ones (not an image, truncated PNG, a PNG header claiming 60000 px,
a JPEG with a second frame header, a multi-picture JPEG, a progressive JPEG with hundreds of scans,
absurd calibrations, a 2 MB calib, made-up HTTP methods, broken multipart, wrong content types,
missing fields, a client that leaves before its answer, an upload that stalls after announcing
30 MB). The server's resident memory (VmRSS) is sampled every 2 s.

Reported: requests and status counts per kind, every 5xx (the target is none), p50/p99 latency of
the valid 200s and of everything answered, RSS after the first request, after warm-up
(``--warmup``, default 60 s, median of its last 20 s), at the end (median of the last 30 s, which a
large pair in flight lifts), the floors of those windows, idle 5 s after the end, and the drifts
end - warm-up and idle - warm-up (target < 100 MB). The series is in the JSON. The load is bounded: 4 clients, one server, loopback only.

    nice -n 10 python -m bench.experiments.soak [--duration 600] [--warmup 60] [--json build/bench/soak.json]
"""

from __future__ import annotations

from bench import common  # noqa: I001 - first: pins the BLAS threads before numpy loads

if __name__ == "__main__":
    common.pin_threads(common.threads_from_argv(default=1))

import argparse  # noqa: E402
import json  # noqa: E402
import random  # noqa: E402
import socket  # noqa: E402
import struct  # noqa: E402
import threading  # noqa: E402
import time  # noqa: E402
import zlib  # noqa: E402
from collections import Counter, defaultdict  # noqa: E402
from pathlib import Path  # noqa: E402

from tqdm import tqdm  # noqa: E402

CLIENTS = 4


def _rss_mb(pid: int) -> float | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    except OSError:
        return None
    return None


def _png_chunk(kind: bytes, payload: bytes) -> bytes:
    return struct.pack(">I", len(payload)) + kind + payload + struct.pack(">I", zlib.crc32(kind + payload))


def _segment(marker: int, payload: bytes) -> bytes:
    return bytes([0xFF, marker]) + struct.pack(">H", len(payload) + 2) + payload


def build_inputs() -> dict:
    """Encoded valid pairs and hostile payloads, built once."""
    import cv2
    import numpy as np

    pair = common.demo_pair()
    left_png, right_png, calib = pair.left_path.read_bytes(), pair.right_path.read_bytes(), pair.calib_path.read_bytes()
    left = cv2.imread(str(pair.left_path), cv2.IMREAD_COLOR)
    right = cv2.imread(str(pair.right_path), cv2.IMREAD_COLOR)
    jpg = lambda im, *p: cv2.imencode(".jpg", im, list(p))[1].tobytes()  # noqa: E731
    left_jpg, right_jpg = jpg(left), jpg(right)
    h, w = left.shape[:2]
    big = [cv2.imencode(".png", cv2.resize(im, (3 * w, 3 * h), interpolation=cv2.INTER_LINEAR))[1].tobytes()
           for im in (left, right)]
    # the calib scaled to the 3x pair: P2/P3 rows 0-1 times 3
    from geometry.calib import parse_calib

    kc = parse_calib(calib.decode())
    p2, p3 = kc.P2.copy(), kc.P3.copy()
    p2[:2] *= 3
    p3[:2] *= 3
    big_calib = (f"P2: {' '.join(map(repr, p2.ravel().tolist()))}\nP3: {' '.join(map(repr, p3.ravel().tolist()))}\n")
    fx, cx, cy = kc.P2[0, 0], kc.P2[0, 2], kc.P2[1, 2]
    baseline = (kc.P2[0, 3] - kc.P3[0, 3]) / fx
    intrinsics = {"fx": str(fx), "fy": str(kc.P2[1, 1]), "cx": str(cx), "cy": str(cy), "baseline": str(baseline)}
    sof = _segment(0xC0, struct.pack(">BHHB", 8, 8000, 16000, 3) + b"\x01\x22\x00\x02\x11\x01\x03\x11\x01")
    prog = jpg(left, cv2.IMWRITE_JPEG_PROGRESSIVE, 1)
    last_scan = prog.rindex(b"\xff\xda")
    many_scans = prog[:-2] + prog[last_scan:-2] * 400 + b"\xff\xd9"
    ihdr = struct.pack(">IIBBBBB", 60000, 60000, 8, 2, 0, 0, 0)
    bomb = (b"\x89PNG\r\n\x1a\n" + _png_chunk(b"IHDR", ihdr) + _png_chunk(b"IDAT", zlib.compress(b"\0" * 64))
            + _png_chunk(b"IEND", b""))
    absurd = []
    for tx2, tx3, fxx, cxx in ((1e308, -1e308, fx, cx), (0.0, -fx * 1e297, fx, cx), (0.0, -1e308 * 0.5, 1e308, cx),
                               (0.0, -fx * 0.5, fx, 1e12), (0.0, -fx * 0.5, fx, -1e6)):
        row = lambda f, c, t: f"{f!r} 0 {c!r} {t!r} 0 {f!r} {cy!r} 0 0 0 1 0"  # noqa: E731
        absurd.append(f"P2: {row(fxx, cxx, tx2)}\nP3: {row(fxx, cxx, tx3)}\n".encode())
    bom_calib = b"\xef\xbb\xbf\r\n" + calib.replace(b"\n", b"\r\n\r\n")
    return {"left_png": left_png, "right_png": right_png, "calib": calib, "left_jpg": left_jpg,
            "right_jpg": right_jpg, "big": big, "big_calib": big_calib.encode(), "intrinsics": intrinsics,
            "multi_sof": left_jpg[:2] + sof + left_jpg[2:], "mpo": left_jpg + left_jpg, "many_scans": many_scans,
            "bomb": bomb, "truncated": left_png[: len(left_png) // 2], "absurd": absurd, "bom_calib": bom_calib,
            "huge_calib": calib + b"# padding padding padding padding padding padding padding\n" * 36_000}


def _files(left: bytes, right: bytes, calib: bytes | None = None) -> dict:
    files = {"left": ("left.png", left, "image/png"), "right": ("right.png", right, "image/png")}
    if calib is not None:
        files["calib"] = ("calib.txt", calib, "text/plain")
    return files


def _stalled_upload(url: str) -> str:
    """Announce 30 MB, send 1 KB, wait for the server's answer (408 after its grace period)."""
    host, port = url.rsplit("//", 1)[1].split(":")
    with socket.create_connection((host, int(port)), timeout=60) as s:
        s.sendall(b"POST /detect HTTP/1.1\r\nHost: soak\r\nContent-Type: multipart/form-data; boundary=b\r\n"
                  b"Content-Length: 30000000\r\n\r\n--b\r\n" + b"x" * 1024)
        answer = s.recv(64)
    return answer.split(b" ", 2)[1].decode() if answer.startswith(b"HTTP/1.1 ") else "no-answer"


# kind -> (weight, valid?)
MIX = {"valid_png": (30, True), "valid_jpeg": (8, True), "valid_intrinsics": (5, True), "valid_bom_calib": (3, True),
       "valid_3x": (3, True), "not_image": (4, False), "truncated_png": (3, False), "png_bomb": (3, False),
       "multi_sof": (3, False), "mpo": (2, False), "many_scans": (3, False), "absurd_calib": (5, False),
       "huge_calib": (2, False), "made_up_method": (4, False), "broken_multipart": (3, False),
       "wrong_content_type": (3, False), "missing_field": (3, False), "client_gone": (3, False),
       "stalled_upload": (1, False)}


def one_request(kind: str, client, url: str, d: dict, rng: random.Random):
    """Send one request of ``kind``; returns its status (int) or a string for client-side outcomes."""
    import httpx

    post = lambda **kw: client.post(url + "/detect", **kw).status_code  # noqa: E731
    if kind == "valid_png":
        return post(files=_files(d["left_png"], d["right_png"], d["calib"]))
    if kind == "valid_jpeg":
        return post(files=_files(d["left_jpg"], d["right_jpg"], d["calib"]))
    if kind == "valid_intrinsics":
        return post(files=_files(d["left_png"], d["right_png"]), data=d["intrinsics"])
    if kind == "valid_bom_calib":
        return post(files=_files(d["left_png"], d["right_png"], d["bom_calib"]))
    if kind == "valid_3x":
        return post(files=_files(d["big"][0], d["big"][1], d["big_calib"]))
    if kind == "not_image":
        return post(files=_files(b"GIF89a" + rng.randbytes(200), d["right_png"], d["calib"]))
    if kind == "truncated_png":
        return post(files=_files(d["truncated"], d["right_png"], d["calib"]))
    if kind == "png_bomb":
        return post(files=_files(d["bomb"], d["bomb"], d["calib"]))
    if kind == "multi_sof":
        return post(files=_files(d["multi_sof"], d["right_jpg"], d["calib"]))
    if kind == "mpo":
        return post(files=_files(d["mpo"], d["right_jpg"], d["calib"]))
    if kind == "many_scans":
        return post(files=_files(d["many_scans"], d["right_jpg"], d["calib"]))
    if kind == "absurd_calib":
        return post(files=_files(d["left_png"], d["right_png"], rng.choice(d["absurd"])))
    if kind == "huge_calib":
        return post(files=_files(d["left_png"], d["right_png"], d["huge_calib"]))
    if kind == "made_up_method":
        return client.request(f"X{rng.randrange(10**6)}", url + "/detect").status_code
    if kind == "broken_multipart":
        return client.post(url + "/detect", content=rng.randbytes(500),
                           headers={"content-type": "multipart/form-data; boundary=zz"}).status_code
    if kind == "wrong_content_type":
        return client.post(url + "/detect", json={"left": "x"}).status_code
    if kind == "missing_field":
        return post(files={"left": ("l.png", d["left_png"], "image/png")}, data={"calib": d["calib"].decode()})
    if kind == "client_gone":
        try:
            return client.post(url + "/detect", files=_files(d["left_png"], d["right_png"], d["calib"]),
                               timeout=0.05).status_code
        except httpx.TimeoutException:
            return "client-left"
    if kind == "stalled_upload":
        return _stalled_upload(url)
    raise ValueError(kind)


def run(duration_s: float, warmup_s: float, threads: int, seed: int) -> dict:
    import httpx

    data = build_inputs()
    model = common.REPO / "service" / "models" / "default.onnx"
    rows: list[tuple[str, object, float, float]] = []
    rss: list[tuple[float, float]] = []
    lock = threading.Lock()
    with common.Server(model, threads=threads) as server:
        pid = server.proc.pid
        with httpx.Client(timeout=120) as c:
            c.post(server.url + "/detect", files=_files(data["left_png"], data["right_png"], data["calib"]))
        rss_first = _rss_mb(pid)
        t_start = time.monotonic()
        deadline = t_start + duration_s
        stop = threading.Event()

        def sampler() -> None:
            while not stop.is_set():
                value = _rss_mb(pid)
                if value is not None:
                    rss.append((time.monotonic() - t_start, value))
                stop.wait(2.0)

        kinds, weights = list(MIX), [w for w, _ in MIX.values()]

        def client_loop(i: int) -> None:
            rng = random.Random(seed + i)
            with httpx.Client(timeout=120) as client:
                while time.monotonic() < deadline:
                    kind = rng.choices(kinds, weights)[0]
                    t0 = time.perf_counter()
                    try:
                        status = one_request(kind, client, server.url, data, rng)
                    except (httpx.HTTPError, OSError) as exc:
                        status = f"exception:{type(exc).__name__}"
                    ms = (time.perf_counter() - t0) * 1e3
                    with lock:
                        rows.append((kind, status, ms, time.monotonic() - t_start))

        sampler_thread = threading.Thread(target=sampler, daemon=True)
        sampler_thread.start()
        workers = [threading.Thread(target=client_loop, args=(i,), daemon=True) for i in range(CLIENTS)]
        for w in workers:
            w.start()
        with tqdm(total=int(duration_s), desc="soak", unit="s") as bar:
            while any(w.is_alive() for w in workers):
                time.sleep(1.0)
                bar.n = min(int(time.monotonic() - t_start), int(duration_s))
                bar.set_postfix(requests=len(rows), rss_mb=f"{rss[-1][1]:.0f}" if rss else "-")
        for w in workers:
            w.join()
        time.sleep(5.0)  # idle: what the server keeps once the traffic stops
        rss_idle = _rss_mb(pid)
        stop.set()
        sampler_thread.join()
        with httpx.Client(timeout=30) as c:
            final_health = c.get(server.url + "/readyz").status_code
    return summarize(rows, rss, rss_first, rss_idle, warmup_s, duration_s, final_health, threads)


def _pct(values: list[float], q: float) -> float | None:
    import numpy as np

    return float(np.percentile(values, q)) if values else None


def summarize(rows, rss, rss_first, rss_idle, warmup_s, duration_s, final_health, threads) -> dict:
    import numpy as np

    by_kind: dict[str, Counter] = defaultdict(Counter)
    for kind, status, _, _ in rows:
        by_kind[kind][str(status)] += 1
    server_errors = [(k, s, round(t, 1)) for k, s, _, t in rows if isinstance(s, int) and s >= 500]
    valid_ms = [ms for k, s, ms, _ in rows if MIX[k][1] and s == 200]
    answered_ms = [ms for _, s, ms, _ in rows if isinstance(s, int)]
    warm = [v for t, v in rss if warmup_s - 20 <= t <= warmup_s] or [v for _, v in rss[:5]]
    end = [v for t, v in rss if t >= duration_s - 30] or [v for _, v in rss[-5:]]
    rss_warm, rss_end = float(np.median(warm)), float(np.median(end))
    return {"machine": common.machine_record(threads), "duration_s": duration_s, "clients": CLIENTS,
            "requests": len(rows), "status_by_kind": {k: dict(v) for k, v in sorted(by_kind.items())},
            "server_errors_5xx": len(server_errors), "server_error_samples": server_errors[:20],
            "client_exceptions": sum(1 for _, s, _, _ in rows if str(s).startswith("exception")),
            "valid_200": {"n": len(valid_ms), "p50_ms": _pct(valid_ms, 50), "p99_ms": _pct(valid_ms, 99)},
            "answered": {"n": len(answered_ms), "p50_ms": _pct(answered_ms, 50), "p99_ms": _pct(answered_ms, 99)},
            "rss_mb": {"after_first_request": rss_first, "after_warmup": rss_warm, "end": rss_end,
                       "max": max(v for _, v in rss) if rss else None, "idle_after_end": rss_idle,
                       "drift_end_minus_warmup": rss_end - rss_warm,
                       "idle_minus_first_request": (rss_idle - rss_first) if rss_idle and rss_first else None,
                       "idle_minus_warmup": (rss_idle - rss_warm) if rss_idle else None,
                       # the lowest sample of a window: what stays when no large pair is in flight
                       "floor_warmup": min(warm), "floor_last_60s": min(v for t, v in rss if t >= duration_s - 60)
                       if any(t >= duration_s - 60 for t, _ in rss) else None},
            "rss_series": [(round(t, 1), round(v, 1)) for t, v in rss],
            "readyz_at_end": final_health}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--duration", type=float, default=600.0, help="seconds of traffic (default 600)")
    p.add_argument("--warmup", type=float, default=60.0, help="seconds before the RSS reference (default 60)")
    p.add_argument("--threads", type=int, default=1, help="onnxruntime threads of the server (default 1)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", type=Path, default=common.CACHE / "soak.json", help="where to write the result")
    args = p.parse_args()
    result = run(args.duration, args.warmup, args.threads, args.seed)
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(result, indent=2))
    print(json.dumps({k: result[k] for k in ("requests", "server_errors_5xx", "valid_200", "answered", "rss_mb",
                                             "readyz_at_end")}, indent=2))
    print(f"written to {args.json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
