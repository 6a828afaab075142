"""Profile of one /detect request, stage by stage, in this process: where the non-network time goes.

Each pair (the demo pair x ``--demo-repeats`` + ``--synthetic`` 1242x375 pairs) goes through the
served code path one stage at a time, with the wall time and the CPU time of each stage:

===================  =======================================================================
http                 uvicorn's HTTP parser on the request's bytes: httptools (what the serve
                     extra installs), with h11's time beside it
multipart            starlette's ``MultiPartParser`` on the body httpx sends (64 KiB chunks)
checks               calib parse (``read_calib_bytes`` + ``stereo_from_text``), both images'
                     structure walks and limits (``read_header`` + ``check_limits``)
decode               ``decode_pair`` (both images at once, the right one on the decode pool)
preprocess           ``InputPolicy.to_tensor`` of both images (resize, pad, float32 NCHW)
network              ``Detector.run_network`` on the chosen backend
rescale              detections back to the submitted pixels, clipped, score threshold
estimate / align     ``geometry.pipeline.objects3d.estimate_objects`` without alignment, then with it:
                     align is the difference (both timed with this file's clocks)
document             ``service.inference.results.result_document`` (records, corners)
response             what FastAPI does with it: validate against ``DetectResponse``, dump to
                     JSON types, ``json.dumps`` (``--orjson``: orjson's time beside it)
trim                 ``service.request.memory.release_memory`` (glibc ``malloc_trim``) after the pair:
                     now run by a background thread, so not summed into the request
===================  =======================================================================

"before" rows time the code a stage replaced on the same inputs, alternating with the current
code: decode via ``IMREAD_UNCHANGED`` + ``to_rgb8`` (BGR result, flip copy); "preprocess (split)"
times an alternative that was tried and not kept (each channel written once from a ``cv2.split``
plane, only the padding zeroed). CPU time is the process's (all
threads) for the multi-threaded stages (decode, network) and the calling thread's for the
others. HTTP itself (uvicorn, loopback, the client) is not in this process: bench/bench_e2e.py
measures it over a real server ("handler rest" and "transport").

    python -m bench.experiments.bench_request_profile [--backend openvino] [--threads 2] [--synthetic 10]
        [--demo-repeats 5] [--rounds 2] [--json OUT]
"""

from __future__ import annotations

from bench import common  # noqa: I001 - first: pins the BLAS threads before numpy loads

if __name__ == "__main__":
    common.pin_threads(common.threads_from_argv())

import argparse  # noqa: E402
import asyncio  # noqa: E402
import json  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

STAGES = ("http", "multipart", "checks", "decode", "preprocess", "network", "rescale", "estimate", "align",
          "document", "response")
PROCESS_CPU = {"decode", "decode (before)", "network"}  # stages that run on several threads


def _clock(stage: str):
    return time.process_time if stage in PROCESS_CPU else time.thread_time


def before_decode(data: bytes) -> np.ndarray:
    """The decode this replaced: OpenCV's BGR(A) result, then to_rgb8 (flip copy)."""
    import cv2

    from geometry.kitti.dataset import to_rgb8

    return to_rgb8(cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED))


def before_decode_pair(left: bytes, right: bytes) -> tuple[np.ndarray, np.ndarray]:
    """Both images the old way, at once as decode_pair does (the right one on its pool)."""
    from service.request.images import _DECODE_POOL

    future = _DECODE_POOL.submit(before_decode, right)
    return before_decode(left), future.result()


def split_preprocess(policy, rgb: np.ndarray) -> np.ndarray:
    """The alternative tried (RGB, range 0-255 only): each channel from a cv2.split plane into an
    uninitialised canvas whose padding alone is zeroed."""
    import cv2

    h, w = rgb.shape[:2]
    new_w, new_h = policy.resized_size(w, h)
    if (new_w, new_h) != (w, h):
        rgb = cv2.resize(rgb, (new_w, new_h), interpolation=cv2.INTER_LINEAR)
    pad_w, pad_h = policy.padded_size(new_w, new_h)
    out = np.empty((1, 3, pad_h, pad_w), dtype=np.float32)
    out[0, :, new_h:, :] = 0.0
    out[0, :, :new_h, new_w:] = 0.0
    for c, plane in enumerate(cv2.split(rgb)):
        out[0, c, :new_h, :new_w] = plane
    return out


def http_parsers(body: bytes, content_type: str) -> dict:
    """Functions feeding the whole request (head + body, 64 KiB reads) to httptools and to h11."""
    head = (f"POST /detect HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Type: {content_type}\r\n"
            f"Content-Length: {len(body)}\r\n\r\n").encode()
    chunks = [(head + body)[i:i + 65536] for i in range(0, len(head) + len(body), 65536)]
    out = {}
    try:
        import httptools

        class _Sink:
            def on_body(self, data: bytes) -> None:
                pass

        def with_httptools():
            parser = httptools.HttpRequestParser(_Sink())
            for chunk in chunks:
                parser.feed_data(chunk)

        out["http"] = with_httptools
    except ImportError:
        pass
    import h11

    def with_h11():
        conn = h11.Connection(h11.SERVER)
        for chunk in chunks:
            conn.receive_data(chunk)
            while conn.next_event() not in (h11.NEED_DATA, h11.PAUSED):
                pass

    out["http" if "http" not in out else "http (h11)"] = with_h11
    return out


def multipart_parser(body: bytes, content_type: str):
    """A function parsing ``body`` as starlette does for /detect (the files read back)."""
    from starlette.datastructures import Headers
    from starlette.formparsers import MultiPartParser

    chunks = [body[i:i + 65536] for i in range(0, len(body), 65536)]
    loop = asyncio.new_event_loop()

    async def parse():
        async def stream():
            for chunk in chunks:
                yield chunk

        form = await MultiPartParser(Headers({"content-type": content_type}), stream(), max_files=8,
                                     max_fields=16).parse()
        files = (await form["left"].read(), await form["right"].read(), await form["calib"].read())
        await form.close()
        return files

    return lambda: loop.run_until_complete(parse())


def profile(model: Path, backend: str, threads: int, pairs: list[common.Pair], rounds: int,
            with_orjson: bool) -> dict:
    import httpx
    from pydantic import TypeAdapter

    from service.request.calibration import read_calib_bytes, stereo_from_text
    from service.inference.detector import DetectResult, Detector, run_geometry
    from service.request.images import check_limits, decode_pair, read_header
    from service.request.memory import release_memory
    from service.inference.results import result_document
    from service.schemas import DetectResponse
    from service.settings import ServiceSettings

    settings = ServiceSettings()
    det = Detector(model, intra_op_threads=threads, backend=backend)
    policy = det.info.input_policy
    response_adapter = TypeAdapter(DetectResponse)
    orjson = None
    if with_orjson:
        import orjson
    rows: dict[str, list[tuple[float, float]]] = {}
    objects = []

    def timed(stage: str, fn, *args):
        clock = _clock(stage)
        w0, c0 = time.perf_counter(), clock()
        out = fn(*args)
        rows.setdefault(stage, []).append(((time.perf_counter() - w0) * 1e3, (clock() - c0) * 1e3))
        return out

    blobs = {}
    for p in pairs:
        left, right, calib = common.pair_bytes(p)
        req = httpx.Request("POST", "http://127.0.0.1/detect", files={
            "left": ("left.png", left, "image/png"), "right": ("right.png", right, "image/png"),
            "calib": ("calib.txt", calib, "text/plain")})
        blobs[p.name] = (req.read(), req.headers["content-type"])
    for _ in range(2):  # warm-up: first inference, allocator, pool threads
        det.detect(*decode_pair(*_pair_args(common.pair_bytes(pairs[0]), read_header)),
                   stereo_from_text(common.pair_bytes(pairs[0])[2].decode()))
    for r in range(rounds):
        for k, p in enumerate(pairs):
            body, ctype = blobs[p.name]
            for stage, fn in http_parsers(body, ctype).items():
                timed(stage, fn)
            left_b, right_b, calib_b = timed("multipart", multipart_parser(body, ctype))

            def checks():
                stereo = stereo_from_text(read_calib_bytes(calib_b, max_bytes=settings.max_calib_bytes,
                                                           max_lines=settings.max_calib_lines))
                heads = [read_header(b, f, max_scans=settings.max_jpeg_scans) for f, b in
                         (("left", left_b), ("right", right_b))]
                for f, h in zip(("left", "right"), heads):
                    check_limits(h, f, max_pixels=settings.max_pixels, max_side=settings.max_side,
                                 max_scan_pixels=settings.max_scan_pixels)
                return stereo, heads

            stereo, (lh, rh) = timed("checks", checks)
            # the replaced code and the current code alternate, so drifting load hits both alike
            variants = [("decode", lambda: decode_pair(left_b, lh, right_b, rh)),
                        ("decode (before)", lambda: before_decode_pair(left_b, right_b))]
            for name, fn in (variants if (r + k) % 2 == 0 else variants[::-1]):
                out = timed(name, fn)
                if name == "decode":
                    left, right = out
            pre = [("preprocess", lambda: (policy.to_tensor(left), policy.to_tensor(right))),
                   ("preprocess (split)", lambda: (split_preprocess(policy, left), split_preprocess(policy, right)))]
            for name, fn in (pre if (r + k) % 2 == 0 else pre[::-1]):
                out = timed(name, fn)
                if name == "preprocess":
                    left_in, right_in = out
            dets = timed("network", det.run_network, left_in, right_in)
            h, w = left.shape[:2]
            new_w, new_h = policy.resized_size(w, h)

            def rescale():
                d = dets.rescaled(w / new_w, h / new_h).clipped(w, h)
                threshold = settings.score_threshold
                return d[d.scores >= threshold] if threshold is not None and len(d) else d

            dets = timed("rescale", rescale)
            geo_args = dict(image_size=(w, h), dimension_priors=det._dimension_priors, silhouette=det.silhouette)
            # estimate alone, then the whole geometry (estimate + align): align = the difference,
            # so both get a CPU time (the geometry's own timing_ms clocks are wall time only)
            timed("estimate", lambda: run_geometry(dets, stereo, left, right, align=False, **geo_args))
            objs, _ = timed("geometry", lambda: run_geometry(dets, stereo, left, right, align=True, **geo_args))
            (gw, gc), (ew, ec) = rows["geometry"][-1], rows["estimate"][-1]
            rows.setdefault("align", []).append((gw - ew, gc - ec))
            objects.append(int(objs.valid.sum()))
            result = DetectResult(dets, objs, (w, h), {})
            timing = {s: 1.0 for s in ("decode", "preprocess", "network", "estimate", "align", "total")}
            doc = timed("document", result_document, result, det.info, timing, stereo)

            def response():  # FastAPI's serialize_response + JSONResponse.render for a response_model
                content = response_adapter.dump_python(response_adapter.validate_python(doc), mode="json")
                return json.dumps(content, ensure_ascii=False, allow_nan=False, indent=None,
                                  separators=(",", ":")).encode("utf-8")

            timed("response", response)
            if orjson is not None:
                timed("response (orjson, no validation)", orjson.dumps, doc)
            del left, right, left_in, right_in, dets, objs, result, doc
            timed("trim", release_memory)
    return {"backend": det.info.backend.public(), "rows": rows, "objects": objects}


def _pair_args(blobs, read_header):
    left, right, _ = blobs
    return left, read_header(left, "left"), right, read_header(right, "right")


def summarise(res: dict) -> dict:
    rows = res["rows"]
    per = {}
    for stage, vals in rows.items():
        arr = np.array(vals)
        per[stage] = {"n": len(vals), "wall_p50_ms": float(np.median(arr[:, 0])), "cpu_p50_ms": float(np.median(arr[:, 1]))}
    total_wall = sum(per[s]["wall_p50_ms"] for s in STAGES)
    total_cpu = sum(per[s]["cpu_p50_ms"] for s in STAGES)
    for s in STAGES:
        per[s]["share_wall"] = per[s]["wall_p50_ms"] / total_wall
    net = per["network"]
    return {"stages": per, "sum_wall_p50_ms": total_wall, "sum_cpu_p50_ms": total_cpu,
            "non_network_wall_ms": total_wall - net["wall_p50_ms"],
            "non_network_share_wall": 1 - net["wall_p50_ms"] / total_wall,
            "non_network_without_geometry_ms": total_wall - sum(per[s]["wall_p50_ms"] for s in ("network", "estimate", "align")),
            "objects_per_pair": float(np.mean(res["objects"])) if res["objects"] else 0.0}


def markdown(res: dict) -> str:
    s = res["summary"]
    st = s["stages"]
    L = [f"Backend `{res['backend']['name']}` ({res['backend']['precision']}), {res['threads']} threads, "
         f"{res['pairs']} pairs x {res['rounds']} rounds, {s['objects_per_pair']:.1f} objects per pair; load average "
         f"{res['load_start']} at the start, {res['load_end']} at the end.", "",
         "| stage | wall p50 ms | CPU p50 ms | share of the summed wall p50 |", "|---|---|---|---|"]
    for stage in STAGES:
        x = st[stage]
        L.append(f"| {stage} | {x['wall_p50_ms']:.2f} | {x['cpu_p50_ms']:.2f} | {100 * x['share_wall']:.1f} % |")
        for extra in (f"{stage} (before)", f"{stage} (split)", f"{stage} (orjson, no validation)", f"{stage} (h11)"):
            if extra in st:
                y = st[extra]
                L.append(f"| {extra} | {y['wall_p50_ms']:.2f} | {y['cpu_p50_ms']:.2f} | |")
    if "trim" in st:
        L.append(f"| trim (background thread, not summed) | {st['trim']['wall_p50_ms']:.2f} | "
                 f"{st['trim']['cpu_p50_ms']:.2f} | |")
    L += ["", f"Sum of the stages' p50: {s['sum_wall_p50_ms']:.1f} ms wall ({s['sum_cpu_p50_ms']:.1f} ms CPU); "
          f"non-network {s['non_network_wall_ms']:.1f} ms = {100 * s['non_network_share_wall']:.0f} %, of which "
          f"everything but the network and the geometry {s['non_network_without_geometry_ms']:.1f} ms. "
          f"Geometry per object: estimate {st['estimate']['wall_p50_ms'] / max(s['objects_per_pair'], 1e-9):.2f} ms, "
          f"align {st['align']['wall_p50_ms'] / max(s['objects_per_pair'], 1e-9):.2f} ms (p50 per pair / mean objects)."]
    return "\n".join(L)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--model", default=str(common.REPO / "service" / "models" / "default.onnx"))
    p.add_argument("--backend", default="openvino")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--synthetic", type=int, default=10)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--demo-repeats", type=int, default=5)
    p.add_argument("--rounds", type=int, default=2)
    p.add_argument("--orjson", action="store_true", help="also time orjson.dumps (needs orjson)")
    p.add_argument("--json", default=None)
    args = p.parse_args(argv)
    import cv2

    from service.settings import ServiceSettings

    cv2.setNumThreads(ServiceSettings().opencv_threads)  # as create_app does
    pairs = [common.demo_pair()] * args.demo_repeats
    pairs += common.synthetic_pairs(args.synthetic, args.seed) if args.synthetic else []
    load_start = common.load_average()
    raw = profile(Path(args.model), args.backend, args.threads, pairs, args.rounds, args.orjson)
    res = {"backend": raw["backend"], "threads": args.threads, "pairs": len(pairs), "rounds": args.rounds,
           "load_start": load_start, "load_end": common.load_average(), "summary": summarise(raw),
           "rows": raw["rows"], "machine": common.machine_record(args.threads)}
    print(markdown(res))
    if args.json:
        common.write_json(Path(args.json), res)
    return 0


if __name__ == "__main__":
    sys.exit(main())
