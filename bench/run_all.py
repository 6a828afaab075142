"""``make bench``: every benchmark in one run on one machine; writes docs/BENCHMARKS.md and
docs/benchmarks.png (and the raw figures to build/bench/results.json).

Sections (issue 10): 1 end-to-end /detect over HTTP (lite fp32, lite int8, paper), 2 onnxruntime
against PyTorch eager per preset, 3 efficiency against the measured GEMM peak, 4 non-network
overhead, 5 load with 1 and 2 workers, 6 geometry, evaluation, synthetic data and model size (the
separate scripts, run as subprocesses: bench_geometry.py, bench_eval.py,
bench_synth.py, model_stats.py). The int8 accuracy check (AP_3d within 1 point) scores the
synthetic pairs' /detect responses of fp32 and int8 against their labels.

Models: ``--model`` (lite fp32; default the embedded service/models/default.onnx, else a
random-weight lite export), ``--int8`` (default the embedded int8 model, else quantised here),
``--paper`` (default a random-weight paper export). Random-weight graphs are exported once and
cached in build/bench/models.

    python -m bench.run_all [--quick] [--threads 2] [--model M] [--int8 M] [--paper M] [--skip SECTION ...]

``--quick`` shrinks every section (a few minutes, for development); the full run is sized for
about 15 minutes on 2 cores once the models are cached.
"""

from __future__ import annotations

from bench import common  # noqa: I001 - first: pins the BLAS threads before numpy loads

if __name__ == "__main__":  # imported (run_all, tests): the importer pins
    common.pin_threads(common.threads_from_argv())

import argparse  # noqa: E402
import json  # noqa: E402
import os  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
import traceback  # noqa: E402
from pathlib import Path  # noqa: E402

SECTIONS = ("e2e", "ort_vs_torch", "efficiency", "load", "geometry", "eval", "synth", "model_stats")
HAND_WRITTEN_MARK = "<!-- Everything below this line is hand-written; run_all.py keeps it. -->"

TARGETS = {
    "e2e_p50_ms": 250.0,
    "ort_speedup": 1.5,
    "efficiency": 0.60,
    "overhead_share": 0.15,
    "int8_speedup": 1.5,
    "int8_ap_drop": 1.0,
}


def sizes(quick: bool) -> dict:
    """How much each section does; ``quick`` is the development size."""
    if quick:
        return {"synthetic": 3, "demo_repeats": 2, "paper_synthetic": 1, "ort_pairs": 2, "ort_repeats": 1,
                "paper_ort_pairs": 1, "paper_ort_repeats": 1, "eff_repeats": 2, "paper_eff_repeats": 1,
                "load_clients": [1, 6], "load_duration_s": 4.0, "geometry_frames": 3, "eval_frames": 300,
                "synth_frames": 2, "gemm_size": 1024}
    return {"synthetic": 20, "demo_repeats": 10, "paper_synthetic": 2, "ort_pairs": 4, "ort_repeats": 3,
            "paper_ort_pairs": 1, "paper_ort_repeats": 2, "eff_repeats": 10, "paper_eff_repeats": 1,
            "load_clients": [1, 4, 12], "load_duration_s": 15.0, "geometry_frames": 20, "eval_frames": 3769,
            "synth_frames": 5, "gemm_size": 2048}


def _subprocess_json(args: list[str], env_threads: int, timeout_s: float) -> dict:
    """Run another engineer's bench script with ``--json``; returns its JSON plus the wall time."""
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "out.json"
        env = dict(os.environ, PYTHONPATH=str(common.REPO))
        for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
            env[var] = str(env_threads)
        t0 = time.perf_counter()
        proc = subprocess.run([sys.executable, *args, "--json", str(out)], cwd=common.REPO, env=env,
                              capture_output=True, text=True, timeout=timeout_s)
        wall = time.perf_counter() - t0
        if proc.returncode != 0:
            raise RuntimeError(f"{' '.join(args)} exited {proc.returncode}: {proc.stderr.strip()[-600:]}")
        data = json.loads(out.read_text())
    return {"result": data, "wall_s": wall, "command": " ".join(["python", *args])}


def int8_accuracy(e2e: dict, fp32_label: str, int8_label: str, gt_root: Path) -> dict:
    """AP of the synthetic pairs' /detect responses (fp32 and int8) against their labels."""
    from geometry.eval.kitti_eval import evaluate_folders
    from geometry.kitti.labels import KittiObject, format_labels

    out = {}
    for label in (fp32_label, int8_label):
        rows = [r for r in e2e[label]["rows"] if r["group"] == "synthetic" and r["status"] == 200]
        with tempfile.TemporaryDirectory() as tmp:
            pred = Path(tmp)
            ids = []
            for r in rows:
                frame_id = r["pair"].split("/")[-1]
                ids.append(frame_id)
                objs = [KittiObject(o["class"], -1.0, -1, o["alpha"], o["box_left"],
                                    (o["dimensions"]["height"], o["dimensions"]["width"], o["dimensions"]["length"]),
                                    o["location"], o["rotation_y"], o["score"]) for o in r["records"]]
                (pred / f"{frame_id}.txt").write_text(format_labels(objs))
            split = pred / "split.txt"
            split.write_text("".join(i + "\n" for i in ids))
            res = evaluate_folders(gt_root, pred, split=str(split))
        car = res["Car"]["R40"]
        out[label] = {"frames": len(rows), "3d@0.7": car["3d@0.7"], "3d@0.5": car["3d@0.5"], "bev@0.7": car["bev@0.7"],
                      "2d@0.7": car["2d@0.7"]}
    # moderate difficulty, R40, as the paper's headline figure
    out["ap3d_moderate_drop"] = out[fp32_label]["3d@0.7"][1] - out[int8_label]["3d@0.7"][1]
    out["ap3d05_moderate_drop"] = out[fp32_label]["3d@0.5"][1] - out[int8_label]["3d@0.5"][1]
    return out


# ---------------------------------------------------------------------------------------------
# the report

def _get(d, *keys, default=None):
    for k in keys:
        if not isinstance(d, dict) or d.get(k) is None:
            return default
        d = d[k]
    return d


def _f(x, fmt="{:.1f}", none="-") -> str:
    return none if x is None else fmt.format(x)


def evaluate_targets(results: dict) -> list[dict]:
    """One row per target: what, target, measured, status (pass / MISS / n/a / not run), command."""
    rows = []

    def row(name, target, measured, ok, command, note="", na=None):
        status = "not run" if measured is None else ("n/a" if na else ("pass" if ok else "MISS"))
        rows.append({"target": name, "goal": target, "measured": measured, "status": status, "command": command,
                     "note": na or note})

    e2e = results.get("e2e") or {}
    lite = e2e.get("lite_fp32") or {}
    p50 = _get(lite, "all", "client_ms", "p50")
    row("lite fp32 end-to-end /detect p50 (client wall clock, demo + synthetic pairs)", "<= 250 ms",
        _f(p50, "{:.0f} ms", None) if p50 is not None else None, p50 is not None and p50 <= TARGETS["e2e_p50_ms"],
        "python -m bench.bench_e2e --model MODEL.onnx",
        f"server-side total p50 {_f(_get(lite, 'all', 'stages_ms', 'total', 'p50'), '{:.0f}')} ms, "
        f"network p50 {_f(_get(lite, 'all', 'stages_ms', 'network', 'p50'), '{:.0f}')} ms")
    for preset, r in (results.get("ort_vs_torch") or {}).items():
        ratio = r.get("ratio_torch_over_ort")
        row(f"onnxruntime vs PyTorch eager, {preset} (same weights, inputs, {r.get('threads')} threads)", ">= 1.5x",
            _f(ratio, "{:.2f}x", None) if ratio is not None else None, ratio is not None and ratio >= TARGETS["ort_speedup"],
            f"python -m bench.bench_ort_vs_torch --presets {preset}",
            f"torch p50 {_f(_get(r, 'torch_ms', 'p50'), '{:.0f}')} ms, onnxruntime p50 "
            f"{_f(_get(r, 'onnxruntime_ms', 'p50'), '{:.0f}')} ms")
    if not results.get("ort_vs_torch"):
        row("onnxruntime vs PyTorch eager", ">= 1.5x", None, False, "python -m bench.bench_ort_vs_torch")
    eff = results.get("efficiency") or {}
    for label in ("lite_fp32", "paper_fp32"):
        r = _get(eff, "models", label)
        if r is None:
            if label == "lite_fp32":
                row("network FLOP/s as a share of the measured fp32 GEMM peak, lite", ">= 60 %", None, False,
                    "python -m bench.bench_efficiency --model MODEL.onnx")
            continue
        e = r["efficiency"]
        row(f"network FLOP/s as a share of the measured fp32 GEMM peak, {label.replace('_fp32', '')}", ">= 60 %",
            f"{100 * e:.1f} %", e >= TARGETS["efficiency"], "python -m bench.bench_efficiency --model MODEL.onnx",
            f"{r['flops']['gflops']:.2f} GFLOP/pair in {r['network_ms']['p50']:.0f} ms = {r['achieved_gflops']:.1f} "
            f"GFLOP/s vs peak {r['peak_gflops']:.1f} GFLOP/s; inside the conv/GEMM kernels "
            f"{100 * (r.get('conv_kernels_efficiency') or 0):.0f} % of peak")
    share = _get(lite, "all", "overhead", "non_network_share")
    row("non-network overhead share of the lite fp32 end-to-end time", "<= 15 %",
        _f(None if share is None else 100 * share, "{:.1f} %", None) if share is not None else None,
        share is not None and share <= TARGETS["overhead_share"], "python -m bench.bench_e2e --model MODEL.onnx")
    i8 = e2e.get("lite_int8") or {}
    n_fp, n_i8 = _get(lite, "all", "stages_ms", "network", "p50"), _get(i8, "all", "stages_ms", "network", "p50")
    c_fp, c_i8 = _get(lite, "all", "client_ms", "p50"), _get(i8, "all", "client_ms", "p50")
    alt = _get(results, "efficiency", "int8_vs_fp32")
    speed = alt["speedup"] if alt else ((n_fp / n_i8) if n_fp and n_i8 else None)
    how = (f"network alone, fp32 and int8 alternating on {alt['pairs']} pairs x {alt['repeats']}: "
           f"{alt['baseline_ms']['p50']:.0f} vs {alt['other_ms']['p50']:.0f} ms; " if alt else "network stage of section 1; ")
    row("int8 vs fp32 speed-up, lite (network p50)", ">= 1.5x", _f(speed, "{:.2f}x", None) if speed else None,
        speed is not None and speed >= TARGETS["int8_speedup"],
        "python -m bench.run_all (efficiency: int8_vs_fp32)",
        how + f"section 1 (one server after the other): network {_f(n_fp / n_i8 if n_fp and n_i8 else None, '{:.2f}')}x, "
        f"end to end {_f(c_fp / c_i8 if c_fp and c_i8 else None, '{:.2f}')}x")
    acc = results.get("int8_accuracy")
    random_weights = _get(results, "models", "lite_fp32", "random_weights") or _get(results, "models", "lite_int8",
                                                                                     "random_weights")
    drop = _get(acc, "ap3d_moderate_drop")
    fp_ap = _get(acc, "lite_fp32", "3d@0.7")
    weak = fp_ap is not None and fp_ap[1] is not None and fp_ap[1] < 5.0
    na = ("random-weight model: AP is ~0 for both, the comparison says nothing" if random_weights else
          (f"fp32 AP_3d@0.7 moderate is only {fp_ap[1]:.1f}: too low for a 1-point comparison; AP_3d@0.5 "
           f"moderate drops {_get(acc, 'ap3d05_moderate_drop'):+.1f} points" if weak else None))
    row("int8 AP_3d@0.7 (Car, moderate, R40) within 1 point of fp32", "drop <= 1.0",
        _f(drop, "{:+.2f} points", None) if drop is not None else None,
        drop is not None and drop <= TARGETS["int8_ap_drop"], "python -m bench.run_all (int8 accuracy)",
        f"on {_get(acc, 'lite_fp32', 'frames')} synthetic pairs; AP_3d@0.5 moderate drop "
        f"{_f(_get(acc, 'ap3d05_moderate_drop'), '{:+.1f}')}", na=na)
    return rows


def target_lines(results: dict) -> list[str]:
    return [f"[{r['status']:>7s}] {r['target']}: {r['measured']} (target {r['goal']})" for r in evaluate_targets(results)]


def _stage_table(e2e: dict) -> list[str]:
    stages = ("decode", "preprocess", "network", "estimate", "align", "total")
    out = ["| model | requests | errors | objects/pair | client p50 / p95 | " + " | ".join(stages) + " |",
           "|" + "---|" * (5 + len(stages))]
    for label, r in e2e.items():
        g = r["all"]  # the demo pair and the synthetic pairs together (each group: build/bench/results.json)
        if not g["requests"]:
            continue
        cells = [label, str(g["requests"]), str(g["errors"]), _f(g["objects_mean"]),
                 f"{_f(g['client_ms']['p50'], '{:.0f}')} / {_f(g['client_ms']['p95'], '{:.0f}')}"]
        cells += [_f(g["stages_ms"][s]["p50"], "{:.0f}") for s in stages]
        out.append("| " + " | ".join(cells) + " |")
    return out


def render_report(results: dict) -> str:
    m0 = results.get("machine_start", {})
    L = ["# Benchmarks", "",
         f"Generated by `make bench` (`{results.get('command', 'python -m bench.run_all')}`) on "
         f"{m0.get('time_utc', '?')} UTC{' in --quick mode (development sizes)' if results.get('quick') else ''}. "
         "Every figure below comes from this one run on this one machine; raw numbers in "
         "`build/bench/results.json`, chart in [benchmarks.png](benchmarks.png).", "",
         f"- Machine: {m0.get('cpu', '?')}, {m0.get('cpu_count')} cores; every runtime uses "
         f"{m0.get('threads')} threads (onnxruntime intra-op, torch.set_num_threads, BLAS); onnxruntime "
         f"{m0.get('onnxruntime', '?')}, numpy {m0.get('numpy', '?')}, Python {m0.get('python', '?')}.",
         f"- Total run time {_f(results.get('total_seconds'), '{:.0f}')} s."]
    models = results.get("models", {})
    for label, mm in models.items():
        L.append(f"- Model `{label}`: `{Path(mm['path']).relative_to(common.REPO) if mm['path'].startswith(str(common.REPO)) else mm['path']}`"
                 f" ({mm['bytes'] / 1e6:.1f} MB){', **random weights** (timing only)' if mm['random_weights'] else ''}.")
    d = results.get("data", {})
    img = _get(results, "e2e", "lite_fp32", "image") or {}
    L.append(f"- Pairs: the demo pair (`{d.get('demo_left')}`, {img.get('width', '?')}x{img.get('height', '?')}) and "
             f"{d.get('synthetic_pairs')} synthetic 1242x375 pairs (`geometry.synth.dataset.generate_dataset`, seed 0).")
    randoms = [label for label, mm in models.items() if mm.get("random_weights")]
    if randoms:
        L += ["", f"> **Random weights: {', '.join(randoms)}.** Random-weight exports (no trained model of that "
              "kind was given). Their timings are valid for the architecture, but an untrained network emits "
              "arbitrary objects (many or none), so its geometry stages and AP figures mean nothing."]
    mp = results.get("merged_paper")
    if mp:
        L += ["", f"> **paper rows from an earlier run.** The paper preset's rows ({', '.join(mp['items'])}) were "
              f"measured by an earlier `run_all.py` on this machine at {mp['time_utc']} UTC (load average "
              f"{mp['load_average']}), not in this run; every other figure is from this run."]
    if results.get("errors"):
        L += ["", "**Sections that failed in this run:**", ""]
        L += [f"- `{k}`: {v}" for k, v in results["errors"].items()]

    L += ["", "## Targets", "", "| target | goal | measured | status | command | note |", "|---|---|---|---|---|---|"]
    for r in evaluate_targets(results):
        L.append(f"| {r['target']} | {r['goal']} | {r['measured'] or '-'} | **{r['status']}** | `{r['command']}` | "
                 f"{r['note']} |")
    L += ["", "Each script also runs alone (`--help`); `--quick` shortens the whole run."]

    e2e = results.get("e2e")
    L += ["", "## 1. End-to-end POST /detect over HTTP", "",
          f"`stereo-rcnn serve` per model (1 worker, {m0.get('threads')} threads), one request at a time; "
          "client wall clock and the server's `timing_ms`, ms.", "",
          "Command: `python -m bench.bench_e2e --model MODEL.onnx [--model ...] --synthetic 20 --demo-repeats 10`", ""]
    L += _stage_table(e2e) if e2e else ["(not run)"]

    ovt = results.get("ort_vs_torch")
    L += ["", "## 2. onnxruntime against PyTorch eager", "",
          "The same (random) weights and network inputs, alternating pair by pair; ratio = PyTorch p50 / "
          "onnxruntime p50.", "",
          "Command: `python -m bench.bench_ort_vs_torch --presets tiny lite paper`", ""]
    if ovt:
        L += ["| preset | input (WxH) | runs | PyTorch p50 / p95 ms | onnxruntime p50 / p95 ms | ratio | same detection counts |",
              "|---|---|---|---|---|---|---|"]
        for preset, r in ovt.items():
            L.append(f"| {preset} | {', '.join(r['input_sizes'])} | {r['torch_ms']['n']} | "
                     f"{r['torch_ms']['p50']:.0f} / {r['torch_ms']['p95']:.0f} | {r['onnxruntime_ms']['p50']:.0f} / "
                     f"{r['onnxruntime_ms']['p95']:.0f} | {r['ratio_torch_over_ort']:.2f}x | {r['same_detection_counts']} |")
    else:
        L.append("(not run)")

    eff = results.get("efficiency")
    L += ["", "## 3. Efficiency against the machine's GEMM peak", "",
          "FLOPs (multiply-add = 2) of the graph's Conv, ConvTranspose, Gemm and MatMul nodes on the demo "
          "pair; peak: the best fp32 square MatMul of numpy and onnxruntime in this run.", "",
          "Command: `python -m bench.bench_efficiency --model MODEL.onnx`", ""]
    if eff:
        pk, pk2 = eff["gemm_peak"], eff.get("gemm_peak_after") or {}
        L += [f"GEMM {pk['size']}x{pk['size']}, {pk['threads']} threads: numpy {pk['numpy_gflops']:.1f} GFLOP/s, "
              f"onnxruntime {pk['onnxruntime_gflops']:.1f} GFLOP/s (best of 5; medians {pk['numpy_gflops_median']:.1f} / "
              f"{pk['onnxruntime_gflops_median']:.1f}); again at the end: numpy {_f(pk2.get('numpy_gflops'))}, "
              f"onnxruntime {_f(pk2.get('onnxruntime_gflops'))} GFLOP/s. Peak used (the higher of the two): "
              f"**{eff.get('peak_used_gflops', pk['peak_gflops']):.1f} GFLOP/s**.", "",
              "| model | input | GFLOP/pair (Conv / ConvT / Gemm / MatMul) | network p50 ms (best) | GFLOP/s | % of peak (best) | "
              "conv+GEMM kernels: % of node time, GFLOP/s inside them, % of peak |",
              "|---|---|---|---|---|---|---|"]
        for label, r in eff["models"].items():
            by = r["flops"]["by_op_type_gflops"]
            parts = " / ".join(_f(by.get(k), "{:.2f}", "0") for k in ("Conv", "ConvTranspose", "Gemm", "MatMul"))
            shape = r["flops"]["input_shape"]
            L.append(f"| {label} | {shape[3]}x{shape[2]} | {r['flops']['gflops']:.2f} ({parts}) | "
                     f"{r['network_ms']['p50']:.0f} ({r['network_ms']['min']:.0f}) | {r['achieved_gflops']:.1f} | "
                     f"{100 * r['efficiency']:.1f} % ({100 * r['efficiency_best']:.1f} %) | "
                     f"{100 * (r['conv_kernels_time_share'] or 0):.0f} %, {_f(r['conv_kernels_gflops'])}, "
                     f"{100 * (r['conv_kernels_efficiency'] or 0):.0f} % |")
    else:
        L.append("(not run)")

    ld = results.get("load")
    L += ["", "## 4. Load: concurrent clients against `serve` with 1 and 2 workers", "",
          "The demo pair posted back to back by N client threads (on the same cores) for a fixed time; 1 "
          "inference running and 2 queued per worker, beyond that 503 (clients pause 0.2 s).", "",
          "Command: `python -m bench.bench_load --model MODEL.onnx --clients 1 4 12 --duration 15 --max-queue 2`", ""]
    if ld:
        L += ["| workers x threads | clients | seconds | ok | req/s | p50 / p95 / max ms (200s) | 503s | other errors |",
              "|---|---|---|---|---|---|---|---|"]
        for r in ld["results"]:
            lat = r["latency_ms"]
            L.append(f"| {r['workers']} x {r['threads_per_worker']} | {r['clients']} | {r['duration_s']:.0f} | {r['ok']} | "
                     f"{r['throughput_rps']:.2f} | {_f(lat['p50'], '{:.0f}')} / {_f(lat['p95'], '{:.0f}')} / "
                     f"{_f(lat['p100'], '{:.0f}')} | {r['rejected_503']} | "
                     f"{r['other_errors']}{' ' + ','.join(r['other_error_kinds']) if r['other_errors'] else ''} |")
    else:
        L.append("(not run)")

    L += ["", "## 5. Geometry, evaluation, synthetic data, model size", "",
          "The geometry, evaluation, data and model benchmarks, run by `run_all.py` as "
          "subprocesses (one thread for the numpy-only ones).", ""]
    g = _get(results, "geometry", "result")
    if g:
        L.append(f"- Geometry (`{results['geometry']['command']}`): {g['frames']} frames, {g['objects']} objects; "
                 f"{g['ms_per_object']:.2f} ms per object wall ({g['cpu_ms_per_object']:.2f} ms CPU; target <= 3): "
                 f"estimator {g['estimate_ms_per_object']:.2f} ms, alignment + rectify "
                 f"{g['align_and_rectify_ms_per_object']:.2f} ms per object; {g['ms_per_frame']:.1f} ms per frame.")
    ev = _get(results, "eval", "result")
    if ev:
        L.append(f"- Evaluation (`{results['eval']['command']}`): {ev['frames']} frames, {ev['detections']} detections "
                 f"in {ev['seconds']:.1f} s ({ev['mode']}; target < 60 s for 3769 frames on one core).")
    sy = _get(results, "synth", "result")
    if sy:
        L.append(f"- Synthetic data (`{results['synth']['command']}`): {sy['dataset_cpu_fps']:.2f} frames per CPU-second "
                 f"incl. PNG writing (render alone {sy['render_ms_median']:.0f} ms median per pair; target >= 1 frame/s per core).")
    ms = _get(results, "model_stats", "result")
    if ms:
        L.append(f"- Model size (`{results['model_stats']['command']}`): " + "; ".join(
            f"{r['preset']} {r['params'] / 1e6:.2f} M parameters, {r['gflops_per_pair']:.2f} GFLOP per pair at "
            f"{r['input'][0]}x{r['input'][1]}" for r in ms) + ".")
    for name in ("geometry", "eval", "synth", "model_stats"):
        if results.get(name) is None and name in results.get("errors", {}):
            L.append(f"- {name}: failed, see above.")

    L += ["", "![benchmarks](benchmarks.png)", ""]
    return "\n".join(L)


DEFAULT_NOTES = """## How to read these numbers (hand-written)

(Kept across runs: edit freely below the marker line.)
"""


def write_report(results: dict, out: Path) -> None:
    """docs/BENCHMARKS.md: the generated part, then the hand-written part of the existing file."""
    notes = DEFAULT_NOTES
    if out.is_file():
        text = out.read_text()
        if HAND_WRITTEN_MARK in text:
            notes = text.split(HAND_WRITTEN_MARK, 1)[1].lstrip("\n")
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(render_report(results) + "\n" + HAND_WRITTEN_MARK + "\n\n" + notes)


def merge_paper(results: dict, earlier: dict, source: Path) -> None:
    """Copy the paper rows of an earlier run into ``results`` (the slow preset need not be re-measured
    when only the lite model changed); the report names the run they come from."""
    items = []
    if _get(earlier, "e2e", "paper_fp32") and results.get("e2e") is not None:
        results["e2e"]["paper_fp32"] = earlier["e2e"]["paper_fp32"]
        items.append("e2e")
    if _get(earlier, "ort_vs_torch", "paper") and results.get("ort_vs_torch") is not None:
        results["ort_vs_torch"]["paper"] = earlier["ort_vs_torch"]["paper"]
        items.append("ort_vs_torch")
    if _get(earlier, "efficiency", "models", "paper_fp32") and results.get("efficiency") is not None:
        results["efficiency"]["models"]["paper_fp32"] = earlier["efficiency"]["models"]["paper_fp32"]
        items.append("efficiency")
    ms = _get(earlier, "model_stats", "result")
    if ms and _get(results, "model_stats", "result") is not None:
        have = {r["preset"] for r in results["model_stats"]["result"]}
        results["model_stats"]["result"] += [r for r in ms if r["preset"] not in have]
        items.append("model_stats")
    if _get(earlier, "models", "paper_fp32"):
        results["models"]["paper_fp32"] = earlier["models"]["paper_fp32"]
    results["merged_paper"] = {"source": str(source), "time_utc": _get(earlier, "machine_start", "time_utc"),
                               "load_average": _get(earlier, "machine_start", "load_average"), "items": items}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="small sizes: a few minutes, for development")
    p.add_argument("--threads", type=int, default=2, help="threads for every runtime (default 2 = the cores)")
    p.add_argument("--model", type=Path, help="lite fp32 ONNX (default: service/models/default.onnx or random lite)")
    p.add_argument("--int8", type=Path, help="lite int8 ONNX (default: the embedded one, or quantised here)")
    p.add_argument("--paper", type=Path, help="paper ONNX (default: random-weight paper export)")
    p.add_argument("--lite-checkpoint", type=Path,
                   help="checkpoint of --model for the PyTorch comparison (default: random lite weights)")
    p.add_argument("--skip", nargs="*", default=[], choices=SECTIONS + ("paper",))
    p.add_argument("--out", type=Path, default=common.REPO / "docs" / "BENCHMARKS.md")
    p.add_argument("--chart", type=Path, default=common.REPO / "docs" / "benchmarks.png")
    p.add_argument("--json", type=Path, default=common.CACHE / "results.json")
    p.add_argument("--from-json", type=Path, help="only re-render the report from an earlier results.json")
    p.add_argument("--merge-paper", type=Path,
                   help="with --skip paper: take the paper rows from this earlier results.json (labelled as such)")
    args = p.parse_args(argv)

    from bench import make_chart

    if args.from_json:
        results = common.read_json(args.from_json)
        write_report(results, args.out)
        make_chart.chart(results, args.chart)
        return 0

    size = sizes(args.quick)
    threads = args.threads
    t_start = time.perf_counter()
    results: dict = {"quick": args.quick, "sizes": size, "targets": TARGETS,
                     "machine_start": common.machine_record(threads), "errors": {},
                     "command": "python -m bench.run_all " + " ".join(argv if argv is not None else sys.argv[1:])}
    skip = set(args.skip)

    def section(name: str, fn):
        if name in skip:
            results[name] = None
            return
        print(f"\n=== {name} (load average {common.load_average()}) ===", flush=True)
        t0 = time.perf_counter()
        try:
            results[name] = fn()
        except Exception as exc:  # noqa: BLE001 - a failed section is reported, not hidden
            traceback.print_exc()
            results[name] = None
            results["errors"][name] = f"{type(exc).__name__}: {str(exc)[:800]}"
        results.setdefault("section_seconds", {})[name] = time.perf_counter() - t0
        common.write_json(args.json, results)  # partial results survive a crash later on

    # ---- models and data -------------------------------------------------------------------
    print("=== preparing models and data ===", flush=True)
    lite = args.model or common.default_lite_onnx() or common.random_onnx("lite")
    int8 = args.int8 or (common.default_int8_onnx() if args.model is None else None) or common.int8_onnx(lite)
    with_paper = "paper" not in skip
    paper = (args.paper or common.random_onnx("paper")) if with_paper else None
    pairs = common.synthetic_pairs(size["synthetic"])
    demo = common.demo_pair()
    results["models"] = {
        "lite_fp32": {"path": str(lite), "random_weights": common.onnx_is_random(lite), "bytes": lite.stat().st_size},
        "lite_int8": {"path": str(int8), "random_weights": common.onnx_is_random(int8), "bytes": int8.stat().st_size},
    }
    if paper:
        results["models"]["paper_fp32"] = {"path": str(paper), "random_weights": common.onnx_is_random(paper),
                                           "bytes": paper.stat().st_size}
    results["data"] = {"demo": demo.name, "demo_left": str(demo.left_path.relative_to(common.REPO)),
                       "synthetic_pairs": len(pairs), "synthetic_root": str(common.synthetic_dataset(size["synthetic"]))}

    # ---- 1 + 4: end to end, overhead -------------------------------------------------------
    def e2e():
        from bench import bench_e2e

        models = {"lite_fp32": lite, "lite_int8": int8}
        caps = {}
        if paper:
            models["paper_fp32"] = paper
            caps["paper_fp32"] = size["paper_synthetic"]
        res = bench_e2e.run(models, pairs, demo, demo_repeats=size["demo_repeats"], threads=threads,
                            pairs_per_model=caps)
        return res

    section("e2e", e2e)
    if results.get("e2e") and "lite_int8" in results["e2e"]:
        try:
            results["int8_accuracy"] = int8_accuracy(results["e2e"], "lite_fp32", "lite_int8",
                                                     common.synthetic_dataset(size["synthetic"]))
        except Exception as exc:  # noqa: BLE001
            traceback.print_exc()
            results["errors"]["int8_accuracy"] = f"{type(exc).__name__}: {exc}"

    # ---- 2: onnxruntime vs PyTorch ---------------------------------------------------------
    def ort_vs_torch():
        from bench import bench_ort_vs_torch

        presets = ["tiny", "lite"] + (["paper"] if with_paper else [])
        ckpts, onnx = {}, {}
        if args.lite_checkpoint:
            ckpts["lite"], onnx["lite"] = args.lite_checkpoint, lite
        ort_pairs = [demo] + pairs[: max(size["ort_pairs"] - 1, 0)]
        return bench_ort_vs_torch.run(
            presets, ort_pairs, repeats=size["ort_repeats"], threads=threads, checkpoints=ckpts, onnx=onnx,
            repeats_per_preset={"paper": size["paper_ort_repeats"]},
            pairs_per_preset={"paper": size["paper_ort_pairs"]}, profile=("tiny", "lite"))

    section("ort_vs_torch", ort_vs_torch)

    # ---- 3: efficiency ---------------------------------------------------------------------
    def efficiency():
        from bench import bench_efficiency

        peak = bench_efficiency.gemm_peak(threads, size["gemm_size"])
        out = {"gemm_peak": peak, "models": {}}
        out["models"]["lite_fp32"] = bench_efficiency.efficiency(lite, threads, size["eff_repeats"], peak)
        out["models"]["lite_int8"] = bench_efficiency.efficiency(int8, threads, size["eff_repeats"], peak)
        # int8 against fp32 alternating run by run on the same inputs: the speed-up target's figure
        # (section 1 measures the two servers one after the other, at whatever load each met)
        feeds = bench_efficiency.pair_feeds(lite, [demo] + pairs[:3])
        out["int8_vs_fp32"] = bench_efficiency.compare_networks(lite, int8, feeds, threads,
                                                                max(1, size["eff_repeats"] // 2))
        if paper:
            out["models"]["paper_fp32"] = bench_efficiency.efficiency(paper, threads, size["paper_eff_repeats"], peak,
                                                                      profile_runs=1)
        # the peak once more at the end: the machine is shared, the spread says how much that matters;
        # the higher of the two is the machine's limit (the conservative choice for the efficiency)
        out["gemm_peak_after"] = bench_efficiency.gemm_peak(threads, size["gemm_size"])
        best = max(peak["peak_gflops"], out["gemm_peak_after"]["peak_gflops"])
        for r in out["models"].values():
            bench_efficiency.rescale(r, best)
        out["peak_used_gflops"] = best
        return out

    section("efficiency", efficiency)

    # ---- 5: load ---------------------------------------------------------------------------
    def load():
        from bench import bench_load

        configs = ((1, threads), (2, max(1, threads // 2)))
        return bench_load.run(lite, clients=size["load_clients"], duration_s=size["load_duration_s"], max_queue=2,
                              configs=configs)

    section("load", load)

    # ---- 6: the geometry, evaluation, data and model benchmarks ------------------------------------------------
    section("geometry", lambda: _subprocess_json(
        ["-m", "bench.bench_geometry", "--frames", str(size["geometry_frames"])], 1, 900))
    section("eval", lambda: _subprocess_json(
        ["-m", "bench.bench_eval", "--frames", str(size["eval_frames"])], 1, 900))
    section("synth", lambda: _subprocess_json(
        ["-m", "bench.bench_synth", "--frames", str(size["synth_frames"])], 1, 900))
    section("model_stats", lambda: _subprocess_json(
        ["-m", "bench.model_stats", "--presets", "tiny", "lite", *(["paper"] if with_paper else [])], threads, 900))

    results["machine_end"] = common.machine_record(threads)
    results["total_seconds"] = time.perf_counter() - t_start
    if args.merge_paper and not with_paper:
        merge_paper(results, common.read_json(args.merge_paper), args.merge_paper)
    common.write_json(args.json, results)
    write_report(results, args.out)
    make_chart.chart(results, args.chart)
    print(f"\nwrote {args.out}, {args.chart} and {args.json} in {results['total_seconds']:.0f} s")
    for line in target_lines(results):
        print(line)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
