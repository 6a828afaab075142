"""End-to-end POST /detect over HTTP against a real ``stereo-rcnn serve`` subprocess.

For each model: start ``serve`` on a free loopback port, send one warm-up request, then the demo
pair ``--demo-repeats`` times and each synthetic pair once, one request at a time. Records the
client's wall-clock time per request and the response's ``timing_ms`` (decode, preprocess,
network, estimate, align, total), and reports p50/p95 of each, per group (demo, synthetic, all),
plus the overhead split of section 4: everything that is not the network, as a share of the
client-side total (decode, preprocess = resize + pad, estimate + align = geometry, server other =
multipart parsing / validation / JSON document assembly, transport = HTTP + JSON encoding +
client).

    python -m bench.bench_e2e --model MODEL.onnx [--model OTHER.onnx ...] [--synthetic 20]
        [--demo-repeats 10] [--threads 2] [--json OUT]
"""

from __future__ import annotations

from bench import common  # noqa: I001 - first: pins the BLAS threads before numpy loads

if __name__ == "__main__":  # imported (run_all, tests): the importer pins
    common.pin_threads(common.threads_from_argv())

import argparse  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

from tqdm import tqdm  # noqa: E402

STAGES = ("decode", "preprocess", "network", "estimate", "align", "total")


def _summarise(rows: list[dict]) -> dict:
    ok = [r for r in rows if r["status"] == 200]
    out = {"requests": len(rows), "errors": len(rows) - len(ok),
           "client_ms": common.percentiles(r["client_ms"] for r in ok),
           "stages_ms": {s: common.percentiles(r["timing"].get(s, 0.0) for r in ok) for s in STAGES},
           "objects_mean": (sum(r["objects"] for r in ok) / len(ok)) if ok else None}
    if ok:
        client = sum(r["client_ms"] for r in ok)
        parts = {s: sum(r["timing"].get(s, 0.0) for r in ok) for s in STAGES}
        staged = sum(parts[s] for s in ("decode", "preprocess", "network", "estimate", "align"))
        split = {"decode": parts["decode"], "preprocess": parts["preprocess"],
                 "geometry": parts["estimate"] + parts["align"],
                 "server_other": max(parts["total"] - staged, 0.0),
                 "transport": max(client - parts["total"], 0.0)}
        out["overhead"] = {
            "non_network_share": (client - parts["network"]) / client,
            "share_of_client_total": {k: v / client for k, v in split.items()},
            "network_share": parts["network"] / client,
        }
    return out


def run(models: dict[str, Path], pairs: list[common.Pair], demo: common.Pair, *, demo_repeats: int,
        threads: int, pairs_per_model: dict[str, int] | None = None, progress: bool = True) -> dict:
    """Benchmark each ``{label: onnx_path}``; ``pairs_per_model[label]`` caps the synthetic pairs
    (e.g. fewer for the slow paper preset). Returns ``{label: {"demo", "synthetic", "all", ...}}``."""
    import httpx

    results = {}
    for label, path in models.items():
        n_synth = (pairs_per_model or {}).get(label, len(pairs))
        n_demo = max(1, demo_repeats if n_synth == len(pairs) else min(demo_repeats, n_synth))
        work = [("demo", demo)] * n_demo + [("synthetic", p) for p in pairs[:n_synth]]
        data = {p.name: common.pair_bytes(p) for _, p in work}
        load_before = common.load_average()
        rows = []
        with common.Server(path, threads=threads) as server, httpx.Client(timeout=600.0) as client:
            warm = common.post_detect(client, server.url, data[demo.name])
            if warm.status_code != 200:
                raise RuntimeError(f"{label}: warm-up /detect returned {warm.status_code}: {warm.text[:300]}")
            info = client.get(server.url + "/v1/model").json()
            for group, pair in tqdm(work, desc=f"e2e {label}", unit="req", disable=not progress):
                t0 = time.perf_counter()
                resp = common.post_detect(client, server.url, data[pair.name])
                client_ms = (time.perf_counter() - t0) * 1e3
                doc = resp.json() if resp.status_code == 200 else {}
                row = {"group": group, "pair": pair.name, "status": resp.status_code, "client_ms": client_ms,
                       "timing": doc.get("timing_ms", {}), "objects": len(doc.get("objects", []))}
                if group == "synthetic":
                    row["records"] = doc.get("objects", [])  # scored against the labels (int8 accuracy)
                rows.append(row)
        image = doc.get("image") if rows else None
        results[label] = {
            "model": str(path), "model_name": info.get("name"), "model_version": info.get("version"),
            "preset": info.get("preset"), "random_weights": info.get("version") == "random",
            "threads": threads, "image": image,
            "load_average_before": load_before, "load_average_after": common.load_average(),
            "demo": _summarise([r for r in rows if r["group"] == "demo"]),
            "synthetic": _summarise([r for r in rows if r["group"] == "synthetic"]),
            "all": _summarise(rows), "rows": rows,
        }
    return results


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--model", action="append", required=True, help="ONNX model (repeat for several)")
    p.add_argument("--synthetic", type=int, default=20, help="synthetic pairs (geometry.synth.dataset)")
    p.add_argument("--demo-repeats", type=int, default=10)
    p.add_argument("--threads", type=int, default=2, help="onnxruntime intra-op threads of the server")
    p.add_argument("--json", type=Path)
    args = p.parse_args(argv)
    models = {Path(m).stem: Path(m) for m in args.model}
    pairs = common.synthetic_pairs(args.synthetic) if args.synthetic else []
    res = run(models, pairs, common.demo_pair(), demo_repeats=args.demo_repeats, threads=args.threads)
    for label, r in res.items():
        a = r["all"]
        print(f"{label}: {a['requests']} requests, {a['errors']} errors; client p50 {a['client_ms']['p50']:.1f} ms "
              f"p95 {a['client_ms']['p95']:.1f} ms; network p50 {a['stages_ms']['network']['p50']:.1f} ms; "
              f"non-network {100 * a['overhead']['non_network_share']:.1f} %")
    if args.json:
        common.write_json(args.json, {"machine": common.machine_record(args.threads), "e2e": res})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
