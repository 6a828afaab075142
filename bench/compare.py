"""End to end against another revision: ``stereo-rcnn serve`` of this checkout and of REV, side by side.

    python -m bench.compare [REV] [--pairs 20] [--rounds 3] [--threads 2] [--backend B] [--json build/bench/compare.json]

REV (default ``ee97e2e``) is checked out into ``build/bench/compare/REV`` (a git worktree) and served
with its own packaged model and defaults; this checkout is served with its own (``--backend B``:
this checkout on backend B, e.g. ``auto``). Requests alternate
between the two servers (so that drifting load hits both alike), one at a time, over distinct
synthetic 1242x375 pairs (``bench.common.synthetic_pairs``, never repeated within a round, no result
caching on either side), with the same ``score_threshold`` on both. Reported per side: p50 / p90 of
the client's wall time and of the server's ``timing_ms`` stages, and the ratio of the p50s.
"""

from __future__ import annotations

from bench import common  # noqa: I001 - first: pins the BLAS threads before numpy loads

if __name__ == "__main__":
    common.pin_threads(common.threads_from_argv(default=2))

import argparse  # noqa: E402
import json  # noqa: E402
import subprocess  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

from tqdm import tqdm  # noqa: E402

SCORE_THRESHOLD = 0.05  # the network's own floor: the same boxes enter both pipelines


def checkout(rev: str) -> Path:
    """A worktree of ``rev`` under build/bench/compare (made once, reused)."""
    path = common.CACHE / "compare" / rev
    if not (path / "service").is_dir():
        path.parent.mkdir(parents=True, exist_ok=True)
        subprocess.run(["git", "-C", str(common.REPO), "worktree", "add", "--detach", "--force", str(path), rev],
                       check=True, capture_output=True)
    return path


def _pct(values: list[float], q: float) -> float | None:
    import numpy as np

    return float(np.percentile(values, q)) if values else None


def run(rev: str, pairs: int, rounds: int, threads: int, backend: str | None = None) -> dict:
    import httpx

    other = checkout(rev)
    data = [(p.left_path.read_bytes(), p.right_path.read_bytes(), p.calib_path.read_bytes())
            for p in common.synthetic_pairs(pairs)]
    sides = {"this": (common.REPO, common.REPO / "service" / "models" / "default.onnx"),
             rev: (other, other / "service" / "models" / "default.onnx")}
    wall: dict[str, list[float]] = {name: [] for name in sides}
    stages: dict[str, dict[str, list[float]]] = {name: {} for name in sides}
    servers = {name: common.Server(model, threads=threads, repo=repo, backend=backend if name == "this" else None)
               for name, (repo, model) in sides.items()}
    for server in servers.values():
        server.__enter__()
    try:
        with httpx.Client(timeout=120) as client:
            for server in servers.values():  # warm-up: first-request costs on neither side
                common.post_detect(client, server.url, data[0], params={"score_threshold": SCORE_THRESHOLD})
            order = list(servers)
            with tqdm(total=rounds * len(data) * len(order), desc="compare", unit="req") as bar:
                for r in range(rounds):
                    for i, pair in enumerate(data):
                        for name in (order if (r + i) % 2 == 0 else order[::-1]):
                            t0 = time.perf_counter()
                            res = common.post_detect(client, servers[name].url, pair,
                                                     params={"score_threshold": SCORE_THRESHOLD})
                            wall[name].append((time.perf_counter() - t0) * 1e3)
                            res.raise_for_status()
                            for stage, ms in res.json().get("timing_ms", {}).items():
                                stages[name].setdefault(stage, []).append(ms)
                            bar.update()
    finally:
        for server in servers.values():
            server.__exit__(None, None, None)
    sides_out = {name: {"wall_p50_ms": _pct(wall[name], 50), "wall_p90_ms": _pct(wall[name], 90),
                        "stages_p50_ms": {k: _pct(v, 50) for k, v in sorted(stages[name].items())}}
                 for name in sides}
    return {"machine": common.machine_record(threads), "rev": rev, "pairs": pairs, "rounds": rounds,
            "backend": backend or "default",
            "sides": sides_out, "speedup_p50": sides_out[rev]["wall_p50_ms"] / sides_out["this"]["wall_p50_ms"]}


def format_table(result: dict) -> str:
    rev = result["rev"]
    this = "this checkout" + ("" if result.get("backend", "default") == "default" else f", `--backend {result['backend']}`")
    lines = [f"| | {this} | {rev} |", "|---|---|---|"]
    for key in ("wall_p50_ms", "wall_p90_ms"):
        lines.append(f"| client {key[5:8]} (ms) | {result['sides']['this'][key]:.0f} | {result['sides'][rev][key]:.0f} |")
    stages = sorted(set(result["sides"]["this"]["stages_p50_ms"]) | set(result["sides"][rev]["stages_p50_ms"]))
    for stage in stages:
        a, b = (result["sides"][side]["stages_p50_ms"].get(stage) for side in ("this", rev))
        lines.append(f"| `timing_ms.{stage}` p50 | {'-' if a is None else f'{a:.1f}'} | {'-' if b is None else f'{b:.1f}'} |")
    lines.append(f"\n{rev} / this checkout, p50 client wall time: {result['speedup_p50']:.2f}x")
    return "\n".join(lines) + "\n"


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("rev", nargs="?", default="ee97e2e", help="the revision to compare with (default ee97e2e)")
    p.add_argument("--pairs", type=int, default=20, help="distinct synthetic pairs (default 20)")
    p.add_argument("--rounds", type=int, default=3, help="passes over the pairs (default 3)")
    p.add_argument("--threads", type=int, default=2, help="onnxruntime threads of each server (default 2)")
    p.add_argument("--backend", default=None, help="this checkout's backend (default: its default)")
    p.add_argument("--json", type=Path, default=common.CACHE / "compare.json", help="where to write the result")
    args = p.parse_args()
    result = run(args.rev, args.pairs, args.rounds, args.threads, args.backend)
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(result, indent=2))
    print(format_table(result), end="")
    print(f"written to {args.json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
