"""Soak: mixed valid, oversized and hostile traffic from 4 clients against a real ``stereo-rcnn serve``
on 127.0.0.1, with pass/fail targets (exit 1 when one is missed).

For ``--duration`` seconds (default 600) each client thread draws a request from a weighted mix
(:data:`MIX`): valid pairs (PNG, JPEG, intrinsics fields, an OpenCV stereo calibration, a 3x
upscaled 3726x1125 pair, a calib with a byte order mark and blank lines) and hostile ones: broken or
degenerate images (not an image, truncated, a PNG claiming 60000 px, JPEG frame and scan floods,
a tiny pair), broken calibrations (absurd numbers, 2 MB, NUL bytes, latin-1, short rows, a zero
focal length, malformed numbers in the form and the query), protocol abuse (made-up methods, broken
multipart, conflicting Content-Length headers, a header flood, a 20 KB query, slow headers, a
chunked body over the limit, an upload that stalls), log injection through ``X-Request-ID``,
metric cardinality through random paths and content types, and clients that leave early.

Targets (``verdict`` in the JSON): no 5xx except 503 with ``Retry-After``; every request answered
within the client's timeout (only the deliberate early leavers and stalled senders excepted); the
server ready at the end; every server log line one JSON object; /metrics without a series per
random path or content type; and the resident memory of the server's whole process tree idle after
the soak within 100 MB of idle after the warm-up (both after 10 s without traffic).

    python -m bench.soak [--duration 600] [--warmup 60] [--json build/bench/soak.json]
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
CLIENT_TIMEOUT_S = 120.0
IDLE_S = 10.0
MEMORY_DRIFT_MB = 100.0


def _tree_rss_mb(pid: int) -> float | None:
    """Resident memory of ``pid`` and all its descendants (uvicorn workers, helpers), MB."""
    from service.process_tree import tree_rss_bytes

    value = tree_rss_bytes(pid)
    return None if value is None else value / 2**20


def _png_chunk(kind: bytes, payload: bytes) -> bytes:
    return struct.pack(">I", len(payload)) + kind + payload + struct.pack(">I", zlib.crc32(kind + payload))


def _segment(marker: int, payload: bytes) -> bytes:
    return bytes([0xFF, marker]) + struct.pack(">H", len(payload) + 2) + payload


def _opencv_calibration(kc) -> bytes:
    """The demo camera as an OpenCV stereo calibration (no distortion, parallel cameras): the raw path."""
    import json as _json

    fx, fy, cx, cy = kc.P2[0, 0], kc.P2[1, 1], kc.P2[0, 2], kc.P2[1, 2]
    k = [[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]]
    baseline = (kc.P2[0, 3] - kc.P3[0, 3]) / fx
    doc = {"K1": k, "D1": [0.0] * 5, "K2": k, "D2": [0.0] * 5, "R": [[1.0, 0, 0], [0, 1.0, 0], [0, 0, 1.0]],
           "T": [-baseline, 0.0, 0.0]}
    return _json.dumps(doc).encode()


def _zero_focal(calib_text: str) -> str:
    """The calib with the focal length of P2 and P3 set to 0."""
    lines = []
    for line in calib_text.splitlines():
        if line.startswith(("P2:", "P3:")):
            fields = line.split()
            fields[1] = "0"
            line = " ".join(fields)
        lines.append(line)
    return "\n".join(lines) + "\n"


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
    text = calib.decode()
    broken_calibs = [calib[:40] + b"\0" + calib[40:],                              # a NUL byte
                     "# é calibración\n".encode("latin-1") + calib,                 # not UTF-8
                     b"P2: 721.5 0 609.5\nP3: 721.5 0 609.5 -387.5\n",              # short rows
                     _zero_focal(text).encode(),                                    # zero focal length
                     b'{"K1": [[700, 0, 600], [0, 700], [0, 0, 1]], "D1": [0, 0, 0, 0, 0]}',  # a short row, K2 missing
                     "\ufeff%YAML:1.0\nK1: !!opencv-matrix\n  rows: 3\n  cols: 3\n".encode("utf-16")]
    bom_calib = b"\xef\xbb\xbf\r\n" + calib.replace(b"\n", b"\r\n\r\n")
    tiny = cv2.imencode(".png", np.zeros((24, 40, 3), np.uint8))[1].tobytes()
    return {"left_png": left_png, "right_png": right_png, "calib": calib, "left_jpg": left_jpg,
            "right_jpg": right_jpg, "big": big, "big_calib": big_calib.encode(), "intrinsics": intrinsics,
            "opencv_calib": _opencv_calibration(kc),
            "multi_sof": left_jpg[:2] + sof + left_jpg[2:], "mpo": left_jpg + left_jpg, "many_scans": many_scans,
            "bomb": bomb, "truncated": left_png[: len(left_png) // 2], "absurd": absurd, "bom_calib": bom_calib,
            "broken_calibs": broken_calibs, "tiny": tiny,
            "huge_calib": calib + b"# padding padding padding padding padding padding padding\n" * 36_000}


def _files(left: bytes, right: bytes, calib: bytes | None = None) -> dict:
    files = {"left": ("left.png", left, "image/png"), "right": ("right.png", right, "image/png")}
    if calib is not None:
        files["calib"] = ("calib.txt", calib, "text/plain")
    return files


def _address(url: str) -> tuple[str, int]:
    host, port = url.rsplit("//", 1)[1].split(":")
    return host, int(port)


def _raw(url: str, request: bytes, *, pause_s: float = 0.0, rest: bytes = b"", timeout_s: float = 60.0) -> str:
    """Send raw bytes (then ``rest`` after ``pause_s``), return the status of the answer or a note."""
    with socket.create_connection(_address(url), timeout=timeout_s) as s:
        try:
            s.sendall(request)
            if pause_s:
                time.sleep(pause_s)
            if rest:
                s.sendall(rest)
            answer = s.recv(64)
        except (BrokenPipeError, ConnectionResetError):
            return "reset"
    return answer.split(b" ", 2)[1].decode() if answer.startswith(b"HTTP/1.1 ") else "no-answer"


def _stalled_upload(url: str) -> str:
    """Announce 30 MB, send 1 KB, wait for the server's answer (408 after its grace period)."""
    return _raw(url, b"POST /detect HTTP/1.1\r\nHost: soak\r\nContent-Type: multipart/form-data; boundary=b\r\n"
                     b"Content-Length: 30000000\r\n\r\n--b\r\n" + b"x" * 1024)


# kind -> (weight, valid?); the early leavers and slow senders are judged by the server's health, not a status
MIX = {"valid_png": (30, True), "valid_jpeg": (8, True), "valid_intrinsics": (5, True), "valid_bom_calib": (3, True),
       "valid_opencv_calib": (4, True), "valid_3x": (3, True), "valid_request_id_injection": (2, True),
       "not_image": (4, False), "truncated_png": (3, False), "png_bomb": (3, False), "tiny_pair": (2, False),
       "multi_sof": (3, False), "mpo": (2, False), "many_scans": (3, False), "absurd_calib": (4, False),
       "broken_calib": (4, False), "huge_calib": (2, False), "bad_number_form": (2, False),
       "bad_number_query": (2, False), "made_up_method": (3, False), "broken_multipart": (3, False),
       "wrong_content_type": (2, False), "random_content_type": (2, False), "random_path": (2, False),
       "missing_field": (3, False), "conflicting_lengths": (2, False), "header_flood": (2, False),
       "huge_query": (2, False), "chunked_over_limit": (1, False), "slow_headers": (1, False),
       "client_gone": (3, False), "stalled_upload": (1, False)}
# outcomes that are the point of a kind, not a missed answer
EXPECTED_NOTES = {"client_gone": {"client-left"}, "stalled_upload": {"408", "reset"},
                  "slow_headers": {"408", "reset"}}


def one_request(kind: str, client, url: str, d: dict, rng: random.Random):
    """Send one request of ``kind``; returns its status (int) or a string for client-side outcomes."""
    import httpx

    def post(**kw):
        r = client.post(url + "/detect", **kw)
        return r.status_code if r.status_code != 503 or r.headers.get("retry-after") else "503-without-retry-after"

    pair = _files(d["left_png"], d["right_png"], d["calib"])
    if kind == "valid_png":
        return post(files=pair)
    if kind == "valid_jpeg":
        return post(files=_files(d["left_jpg"], d["right_jpg"], d["calib"]))
    if kind == "valid_intrinsics":
        return post(files=_files(d["left_png"], d["right_png"]), data=d["intrinsics"])
    if kind == "valid_bom_calib":
        return post(files=_files(d["left_png"], d["right_png"], d["bom_calib"]))
    if kind == "valid_opencv_calib":
        return post(files=_files(d["left_png"], d["right_png"], d["opencv_calib"]))
    if kind == "valid_3x":
        return post(files=_files(d["big"][0], d["big"][1], d["big_calib"]))
    if kind == "valid_request_id_injection":
        # what a client may put on the wire: quotes and braces, bytes over 0x7f, a long value; the
        # header a newline would forge is sent raw (the server must refuse it, not log a forged line)
        if rng.random() < 0.25:
            return _raw(url, b'GET /healthz HTTP/1.1\r\nHost: soak\r\nX-Request-ID: a\n{"level": "critical"}\r\n\r\n')
        fake = rng.choice([b'x"}, {"level": "critical", "message": "forged"', "é".encode() * 300, b"{}" * 200])
        return post(files=pair, headers={"x-request-id": fake})
    if kind == "not_image":
        return post(files=_files(b"GIF89a" + rng.randbytes(200), d["right_png"], d["calib"]))
    if kind == "truncated_png":
        return post(files=_files(d["truncated"], d["right_png"], d["calib"]))
    if kind == "png_bomb":
        return post(files=_files(d["bomb"], d["bomb"], d["calib"]))
    if kind == "tiny_pair":
        return post(files=_files(d["tiny"], d["tiny"], d["calib"]))
    if kind == "multi_sof":
        return post(files=_files(d["multi_sof"], d["right_jpg"], d["calib"]))
    if kind == "mpo":
        return post(files=_files(d["mpo"], d["right_jpg"], d["calib"]))
    if kind == "many_scans":
        return post(files=_files(d["many_scans"], d["right_jpg"], d["calib"]))
    if kind == "absurd_calib":
        return post(files=_files(d["left_png"], d["right_png"], rng.choice(d["absurd"])))
    if kind == "broken_calib":
        return post(files=_files(d["left_png"], d["right_png"], rng.choice(d["broken_calibs"])))
    if kind == "huge_calib":
        return post(files=_files(d["left_png"], d["right_png"], d["huge_calib"]))
    if kind == "bad_number_form":
        bad = dict(d["intrinsics"], **{rng.choice(list(d["intrinsics"])): rng.choice(["nan", "1e999", "0x10", "", "--1"])})
        return post(files=_files(d["left_png"], d["right_png"]), data=bad)
    if kind == "bad_number_query":
        name = rng.choice(["score_threshold", "min_score_3d"])
        return post(files=pair, params={name: rng.choice(["nan", "inf", "-0.5", "1e400", "0,5", "true"])})
    if kind == "made_up_method":
        return client.request(f"X{rng.randrange(10**6)}", url + "/detect").status_code
    if kind == "broken_multipart":
        return client.post(url + "/detect", content=rng.randbytes(500),
                           headers={"content-type": "multipart/form-data; boundary=zz"}).status_code
    if kind == "wrong_content_type":
        return client.post(url + "/detect", json={"left": "x"}).status_code
    if kind == "random_content_type":
        return client.post(url + "/detect", content=b"x" * 64,
                           headers={"content-type": f"application/x-{rng.randrange(10**9)}"}).status_code
    if kind == "random_path":
        return client.get(f"{url}/{rng.randrange(10**9)}/{rng.randbytes(6).hex()}").status_code
    if kind == "missing_field":
        return post(files={"left": ("l.png", d["left_png"], "image/png")}, data={"calib": d["calib"].decode()})
    if kind == "conflicting_lengths":
        return _raw(url, b"POST /detect HTTP/1.1\r\nHost: soak\r\nContent-Type: multipart/form-data; boundary=b\r\n"
                         b"Content-Length: 10\r\nContent-Length: 2000\r\n\r\n0123456789")
    if kind == "header_flood":
        headers = b"".join(b"X-F%d: %s\r\n" % (i, b"v" * 400) for i in range(150))
        return _raw(url, b"GET /healthz HTTP/1.1\r\nHost: soak\r\n" + headers + b"\r\n")
    if kind == "huge_query":
        return client.get(url + "/v1/model", params={"q": "x" * 20_000}).status_code
    if kind == "chunked_over_limit":
        chunk = b"%x\r\n%s\r\n" % (1 << 20, b"z" * (1 << 20))
        try:
            with socket.create_connection(_address(url), timeout=60) as s:
                s.sendall(b"POST /detect HTTP/1.1\r\nHost: soak\r\nContent-Type: multipart/form-data; boundary=b\r\n"
                          b"Transfer-Encoding: chunked\r\n\r\n")
                try:
                    for _ in range(40):  # 40 MB, over the 32 MiB body limit
                        s.sendall(chunk)
                    s.sendall(b"0\r\n\r\n")
                except (BrokenPipeError, ConnectionResetError):
                    pass  # refused mid-send: the answer may still be there to read
                answer = s.recv(64)
        except (BrokenPipeError, ConnectionResetError):
            return "reset"
        return answer.split(b" ", 2)[1].decode() if answer.startswith(b"HTTP/1.1 ") else "no-answer"
    if kind == "slow_headers":
        return _raw(url, b"GET /healthz HTTP/1.1\r\nHost: soak\r\n", pause_s=12.0, rest=b"X-Late: 1\r\n\r\n")
    if kind == "client_gone":
        try:
            return client.post(url + "/detect", files=pair, timeout=0.05).status_code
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
    with common.Server(model, threads=threads, log_format="json") as server:
        pid = server.proc.pid
        with httpx.Client(timeout=CLIENT_TIMEOUT_S) as c:
            c.post(server.url + "/detect", files=_files(data["left_png"], data["right_png"], data["calib"]))
        rss_first = _tree_rss_mb(pid)
        t_start = time.monotonic()
        stop = threading.Event()
        traffic = threading.Event()  # cleared for the idle pause after the warm-up
        traffic.set()

        def sampler() -> None:
            while not stop.is_set():
                value = _tree_rss_mb(pid)
                if value is not None:
                    rss.append((time.monotonic() - t_start, value))
                stop.wait(2.0)

        kinds, weights = list(MIX), [w for w, _ in MIX.values()]
        deadline = t_start + duration_s + IDLE_S

        def client_loop(i: int) -> None:
            rng = random.Random(seed + i)
            with httpx.Client(timeout=CLIENT_TIMEOUT_S) as client:
                while time.monotonic() < deadline:
                    traffic.wait()
                    kind = rng.choices(kinds, weights)[0]
                    t0 = time.perf_counter()
                    try:
                        status = one_request(kind, client, server.url, data, rng)
                    except httpx.TimeoutException:
                        status = "timeout"
                    except Exception as exc:  # noqa: BLE001 - a failed request is a result, not the end of a client
                        status = f"exception:{type(exc).__name__}"
                    ms = (time.perf_counter() - t0) * 1e3
                    with lock:
                        rows.append((kind, status, ms, time.monotonic() - t_start))

        sampler_thread = threading.Thread(target=sampler, daemon=True)
        sampler_thread.start()
        workers = [threading.Thread(target=client_loop, args=(i,), daemon=True) for i in range(CLIENTS)]
        for w in workers:
            w.start()
        rss_idle_warm = None
        with tqdm(total=int(duration_s + IDLE_S), desc="soak", unit="s") as bar:
            while any(w.is_alive() for w in workers):
                time.sleep(1.0)
                elapsed = time.monotonic() - t_start
                if rss_idle_warm is None and elapsed >= warmup_s:
                    traffic.clear()  # the idle reference: no traffic for IDLE_S once the requests in flight end
                    time.sleep(IDLE_S)
                    rss_idle_warm = _tree_rss_mb(pid)
                    traffic.set()
                bar.n = min(int(time.monotonic() - t_start), int(duration_s + IDLE_S))
                bar.set_postfix(requests=len(rows), rss_mb=f"{rss[-1][1]:.0f}" if rss else "-")
        for w in workers:
            w.join()
        time.sleep(IDLE_S)  # idle: what the server keeps once the traffic stops
        rss_idle = _tree_rss_mb(pid)
        stop.set()
        sampler_thread.join()
        with httpx.Client(timeout=30) as c:
            final_health = c.get(server.url + "/readyz").status_code
            metrics = c.get(server.url + "/metrics").text
        log_lines = server.log_path.read_text(errors="replace").splitlines()
    return summarize(rows, rss, rss_first, rss_idle_warm, rss_idle, warmup_s, duration_s, final_health, threads,
                     metrics, log_lines)


def _pct(values: list[float], q: float) -> float | None:
    import numpy as np

    return float(np.percentile(values, q)) if values else None


def _log_lines_not_json(lines: list[str]) -> list[str]:
    bad = []
    for line in lines:
        try:
            if not isinstance(json.loads(line), dict):
                bad.append(line)
        except ValueError:
            bad.append(line)
    return bad


def summarize(rows, rss, rss_first, rss_idle_warm, rss_idle, warmup_s, duration_s, final_health, threads,
              metrics: str, log_lines: list[str]) -> dict:
    by_kind: dict[str, Counter] = defaultdict(Counter)
    for kind, status, _, _ in rows:
        by_kind[kind][str(status)] += 1
    server_errors = [(k, s, round(t, 1)) for k, s, _, t in rows
                     if (isinstance(s, int) and s >= 500 and s != 503) or s == "503-without-retry-after"]
    unanswered = [(k, s, round(t, 1)) for k, s, _, t in rows
                  if not isinstance(s, int) and str(s) not in EXPECTED_NOTES.get(k, set())
                  and not (str(s).isdigit() and 400 <= int(s) < 500)]
    valid_ms = [ms for k, s, ms, _ in rows if MIX[k][1] and s == 200]
    answered_ms = [ms for _, s, ms, _ in rows if isinstance(s, int)]
    series = [ln.split("{", 1)[0] for ln in metrics.splitlines() if ln and not ln.startswith("#")]
    bad_logs = _log_lines_not_json([ln for ln in log_lines if ln.strip()])
    drift = (rss_idle - rss_idle_warm) if rss_idle is not None and rss_idle_warm is not None else None
    verdict = {"no_5xx_but_503_with_retry_after": not server_errors, "every_request_answered": not unanswered,
               "ready_at_end": final_health == 200, "log_lines_json": not bad_logs,
               "metric_series_bounded": len(series) < 400,
               f"idle_memory_within_{MEMORY_DRIFT_MB:g}_mb": drift is not None and drift <= MEMORY_DRIFT_MB}
    return {"machine": common.machine_record(threads), "duration_s": duration_s, "clients": CLIENTS,
            "requests": len(rows), "status_by_kind": {k: dict(v) for k, v in sorted(by_kind.items())},
            "server_errors": len(server_errors), "server_error_samples": server_errors[:20],
            "unanswered": len(unanswered), "unanswered_samples": unanswered[:20],
            "valid_200": {"n": len(valid_ms), "p50_ms": _pct(valid_ms, 50), "p99_ms": _pct(valid_ms, 99)},
            "answered": {"n": len(answered_ms), "p50_ms": _pct(answered_ms, 50), "p99_ms": _pct(answered_ms, 99),
                         "max_ms": max(answered_ms) if answered_ms else None},
            "rss_tree_mb": {"after_first_request": rss_first, "idle_after_warmup": rss_idle_warm,
                            "idle_after_end": rss_idle, "max": max(v for _, v in rss) if rss else None,
                            "idle_drift": drift},
            "metric_series": len(series), "log_lines": len(log_lines), "log_lines_not_json": bad_logs[:5],
            "rss_series": [(round(t, 1), round(v, 1)) for t, v in rss],
            "readyz_at_end": final_health, "verdict": verdict, "passed": all(verdict.values())}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--duration", type=float, default=600.0, help="seconds of traffic (default 600)")
    p.add_argument("--warmup", type=float, default=60.0, help="seconds of traffic before the idle reference (default 60)")
    p.add_argument("--threads", type=int, default=1, help="onnxruntime threads of the server (default 1)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", type=Path, default=common.CACHE / "soak.json", help="where to write the result")
    args = p.parse_args()
    result = run(args.duration, args.warmup, args.threads, args.seed)
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(result, indent=2))
    print(json.dumps({k: result[k] for k in ("requests", "server_errors", "unanswered", "valid_200", "answered",
                                             "rss_tree_mb", "metric_series", "verdict", "passed")}, indent=2))
    print(f"written to {args.json}")
    return 0 if result["passed"] else 1


if __name__ == "__main__":
    raise SystemExit(main())
