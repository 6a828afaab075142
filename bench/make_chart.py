"""docs/benchmarks.png from the results of bench/run_all.py (build/bench/results.json).

Four panels: end-to-end stage times per model (p50, stacked, with the 250 ms target), PyTorch vs
onnxruntime per preset, network efficiency against the GEMM peak (with the 60 % target), and
throughput / p95 under load for 1 and 2 workers.

    python -m bench.make_chart [--json build/bench/results.json] [--out docs/benchmarks.png]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

STAGES = ("decode", "preprocess", "network", "estimate", "align")
COLOURS = {"decode": "#8c8c8c", "preprocess": "#bcbd22", "network": "#1f77b4", "estimate": "#ff7f0e",
           "align": "#d62728", "other": "#c7c7c7"}


def _e2e(ax, e2e: dict | None) -> None:
    ax.set_title("1. /detect end to end, p50 per stage")
    if not e2e:
        ax.text(0.5, 0.5, "not run", ha="center", transform=ax.transAxes)
        return
    labels = list(e2e)
    # a model more than 10x slower than the fastest (paper) would flatten the others: named in the title
    fastest = min(e2e[label]["all"]["client_ms"]["p50"] or float("inf") for label in labels)
    slow = [label for label in labels if (e2e[label]["all"]["client_ms"]["p50"] or 0) > 10 * fastest]
    if slow:
        labels = [label for label in labels if label not in slow]
        ax.set_title("1. /detect end to end, p50 per stage ("
                     + ", ".join(f"{s}: {e2e[s]['all']['client_ms']['p50'] / 1e3:.1f} s" for s in slow) + ")")
    bottoms = [0.0] * len(labels)
    for stage in STAGES + ("other",):
        vals = []
        for label in labels:
            g = e2e[label]["all"]
            if stage == "other":
                staged = sum(g["stages_ms"][s]["p50"] or 0 for s in STAGES)
                vals.append(max((g["client_ms"]["p50"] or 0) - staged, 0.0))
            else:
                vals.append(g["stages_ms"][stage]["p50"] or 0.0)
        ax.bar(labels, vals, bottom=bottoms, color=COLOURS[stage], label=stage)
        bottoms = [b + v for b, v in zip(bottoms, vals)]
    ax.axhline(250, color="k", ls="--", lw=1, label="target 250 ms (lite fp32)")
    ax.set_ylabel("ms (client p50 = bar height)")
    ax.legend(fontsize=7)


def _ort(ax, ovt: dict | None) -> None:
    ax.set_title("2. PyTorch eager vs onnxruntime (same weights)")
    if not ovt:
        ax.text(0.5, 0.5, "not run", ha="center", transform=ax.transAxes)
        return
    presets = list(ovt)
    xs = range(len(presets))
    t = [ovt[p]["torch_ms"]["p50"] for p in presets]
    o = [ovt[p]["onnxruntime_ms"]["p50"] for p in presets]
    ax.bar([x - 0.2 for x in xs], t, 0.4, label="PyTorch eager", color="#ff7f0e")
    ax.bar([x + 0.2 for x in xs], o, 0.4, label="onnxruntime", color="#1f77b4")
    for x, p in zip(xs, presets):
        ax.text(x, max(t[x], o[x]) * 1.15, f"{ovt[p]['ratio_torch_over_ort']:.2f}x", ha="center", fontsize=8)
    ax.set_xticks(list(xs), presets)
    ax.set_yscale("log")
    ax.set_ylim(top=max(t + o) * 3)
    ax.set_ylabel("network ms, p50 (log)")
    ax.legend(fontsize=7)


def _eff(ax, eff: dict | None) -> None:
    ax.set_title("3. network FLOP/s vs measured fp32 GEMM peak")
    if not eff:
        ax.text(0.5, 0.5, "not run", ha="center", transform=ax.transAxes)
        return
    labels = list(eff["models"])
    xs = range(len(labels))
    whole = [100 * eff["models"][m]["efficiency"] for m in labels]
    conv = [100 * (eff["models"][m].get("conv_kernels_efficiency") or 0) for m in labels]
    ax.bar([x - 0.2 for x in xs], whole, 0.4, label="whole network", color="#1f77b4")
    ax.bar([x + 0.2 for x in xs], conv, 0.4, label="inside conv/GEMM kernels (int8 ones exceed the fp32 peak)",
           color="#9edae5")
    ax.axhline(60, color="k", ls="--", lw=1, label="target 60 %")
    ax.set_xticks(list(xs), labels)
    ax.set_ylabel(f"% of {eff.get('peak_used_gflops', eff['gemm_peak']['peak_gflops']):.0f} GFLOP/s")
    ax.legend(fontsize=7)


def _load(ax, ld: dict | None) -> None:
    ax.set_title("5. load on 127.0.0.1: throughput and p95")
    if not ld:
        ax.text(0.5, 0.5, "not run", ha="center", transform=ax.transAxes)
        return
    ax2 = ax.twinx()
    configs = sorted({(r["workers"], r["threads_per_worker"]) for r in ld["results"]})
    for i, (w, t) in enumerate(configs):
        rows = [r for r in ld["results"] if (r["workers"], r["threads_per_worker"]) == (w, t)]
        n = [r["clients"] for r in rows]
        ax.plot(n, [r["throughput_rps"] for r in rows], "o-", color=f"C{i}", label=f"{w} worker x {t} thr: req/s")
        ax2.plot(n, [r["latency_ms"]["p95"] or 0 for r in rows], "s--", color=f"C{i}", alpha=0.6,
                 label=f"{w}x{t}: p95 ms")
        for r in rows:
            if r["rejected_503"]:
                ax.annotate(f"{r['rejected_503']}x503", (r["clients"], r["throughput_rps"]), fontsize=7,
                            textcoords="offset points", xytext=(3, 5 + 8 * i))
    ax.set_ylim(bottom=0)
    ax2.set_ylim(bottom=0)
    ax.set_xlabel("concurrent clients")
    ax.set_ylabel("throughput (200s per s)")
    ax2.set_ylabel("p95 latency of 200s, ms")
    h1, l1 = ax.get_legend_handles_labels()
    h2, l2 = ax2.get_legend_handles_labels()
    ax.legend(h1 + h2, l1 + l2, fontsize=7, loc="upper left")


def chart(results: dict, out: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 2, figsize=(13, 9))
    _e2e(axes[0, 0], results.get("e2e"))
    _ort(axes[0, 1], results.get("ort_vs_torch"))
    _eff(axes[1, 0], results.get("efficiency"))
    _load(axes[1, 1], results.get("load"))
    m = results.get("machine_start", {})
    fig.suptitle(f"stereo-rcnn benchmarks, {m.get('cpu', '')}, {m.get('cpu_count')} cores, {m.get('threads')} threads "
                 f"({m.get('time_utc', '')} UTC)"
                 + (" [--quick]" if results.get("quick") else ""), fontsize=10)
    fig.tight_layout()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=90)
    plt.close(fig)
    return out


def main(argv: list[str] | None = None) -> int:
    root = Path(__file__).resolve().parents[1]
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--json", type=Path, default=root / "build" / "bench" / "results.json")
    p.add_argument("--out", type=Path, default=root / "docs" / "benchmarks.png")
    args = p.parse_args(argv)
    print(chart(json.loads(args.json.read_text()), args.out))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
