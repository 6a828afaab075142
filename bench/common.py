"""Shared pieces of the benchmarks: thread pinning, the machine record, percentiles, the models and
the data every benchmark runs on, and a real ``stereo-rcnn serve`` subprocess.

Import this module first (``from bench import common``): :func:`pin_threads` must
run before numpy starts its BLAS thread pool, so scripts call it at the top with their
``--threads`` value (default 2, the core count of the target machine).

Models (all cached under ``build/bench/``, which git ignores):

- ``random_checkpoint(preset)``: a checkpoint of ``build_model(get_preset(preset))`` with
  ``torch.manual_seed(0)`` weights (the checkpoint layout of docs/CONTRACTS.md), so PyTorch and
  onnxruntime can be compared on the very same weights;
- ``random_onnx(preset)``: that checkpoint exported with :func:`export.onnx_export.export_checkpoint`;
- ``int8_onnx(fp32)``: :func:`export.quantize.quantize_int8` of a float32 graph, calibrated on
  the synthetic benchmark pairs.

The embedded default model (``service/models/default.onnx``) replaces the random lite graph
whenever it exists (``default_lite_onnx``); its int8 sibling likewise (``default_int8_onnx``).
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
CACHE = REPO / "build" / "bench"
_THREAD_VARS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMEXPR_NUM_THREADS")

def threads_from_argv(argv: list[str] | None = None, default: int = 2) -> int:
    """The ``--threads N`` value of a command line, read before argparse (and before numpy)."""
    argv = sys.argv[1:] if argv is None else argv
    for i, arg in enumerate(argv):
        if arg == "--threads" and i + 1 < len(argv):
            return int(argv[i + 1])
        if arg.startswith("--threads="):
            return int(arg.split("=", 1)[1])
    return default


def pin_threads(threads: int) -> None:
    """Fix the BLAS/OpenMP thread count of this process and of its children (env variables)."""
    if "numpy" in sys.modules and os.environ.get("OPENBLAS_NUM_THREADS") != str(threads):
        # too late for OpenBLAS's pool; the GEMM peak would be measured with the wrong count
        print(f"warning: numpy imported before pin_threads({threads})", file=sys.stderr)
    for var in _THREAD_VARS:
        os.environ[var] = str(threads)


import json  # noqa: E402
import platform  # noqa: E402
import shutil  # noqa: E402
import signal  # noqa: E402
import socket  # noqa: E402
import subprocess  # noqa: E402
import time  # noqa: E402
from dataclasses import dataclass  # noqa: E402


def load_average() -> list[float]:
    """1, 5 and 15 minute load averages (the machine is shared: timings are read beside this)."""
    return [round(x, 2) for x in os.getloadavg()]


def machine_record(threads: int) -> dict:
    """What the numbers were measured on."""
    import numpy as np

    rec = {"cpu_count": os.cpu_count(), "threads": threads, "python": platform.python_version(),
           "numpy": np.__version__, "machine": platform.machine(), "load_average": load_average(),
           "time_utc": time.strftime("%Y-%m-%d %H:%M:%S", time.gmtime())}
    try:
        with open("/proc/cpuinfo") as fh:
            rec["cpu"] = next((ln.split(":", 1)[1].strip() for ln in fh if ln.startswith("model name")), "")
    except OSError:
        rec["cpu"] = platform.processor()
    try:
        import onnxruntime

        rec["onnxruntime"] = onnxruntime.__version__
    except ImportError:
        pass
    return rec


def percentiles(values_ms, qs=(50, 95)) -> dict:
    """``{"p50": ..., "p95": ..., "n": ...}`` of a sequence of milliseconds (None when empty)."""
    import numpy as np

    arr = np.asarray(list(values_ms), dtype=np.float64)
    out = {f"p{q}": (float(np.percentile(arr, q)) if arr.size else None) for q in qs}
    out["n"] = int(arr.size)
    out["mean"] = float(arr.mean()) if arr.size else None
    return out


def read_json(path: Path) -> dict:
    return json.loads(Path(path).read_text())


def write_json(path: Path, obj) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(obj, indent=2, default=float) + "\n")


# ---------------------------------------------------------------------------------------------
# data

@dataclass(frozen=True)
class Pair:
    """One stereo pair as the client sends it: encoded files plus the calib text."""

    name: str
    left_path: Path
    right_path: Path
    calib_path: Path

    @property
    def focal_px(self) -> float:
        """The left camera's focal length (pixels): the input policy scales each camera by it."""
        from geometry.calib import read_calib

        return read_calib(self.calib_path).stereo.fx


def demo_pair() -> Pair:
    """The packaged demo pair (service/demo/) once committed, else the KITTI frame of the tests."""
    demo = REPO / "service" / "demo"
    if (demo / "left.png").is_file() and (demo / "right.png").is_file() and (demo / "calib.txt").is_file():
        return Pair("demo", demo / "left.png", demo / "right.png", demo / "calib.txt")
    kd = REPO / "tests" / "data" / "kitti_demo"
    return Pair("kitti_demo", kd / "image_2" / "srcnn_demo.png", kd / "image_3" / "srcnn_demo.png",
                kd / "calib" / "srcnn_demo.txt")


def synthetic_dataset(count: int, seed: int = 0) -> Path:
    """A KITTI-layout synthetic set of ``count`` frames (cached; ``geometry.synth.dataset``, no torch)."""
    from geometry.synth.dataset import generate_dataset

    root = CACHE / "data" / f"synth_{count}_s{seed}"
    marker = root / "synth.json"
    if marker.is_file() and read_json(marker).get("complete"):
        return root
    if root.exists():
        shutil.rmtree(root)
    # val_fraction 1.0: every frame is in val.txt, so predict/evaluate see all of them
    generate_dataset(root, count, seed, val_fraction=1.0, progress=True)
    return root


def synthetic_pairs(count: int, seed: int = 0) -> list[Pair]:
    root = synthetic_dataset(count, seed)
    train = root / "training"
    ids = sorted(p.stem for p in (train / "image_2").glob("*.png"))
    return [Pair(f"synth/{i}", train / "image_2" / f"{i}.png", train / "image_3" / f"{i}.png",
                 train / "calib" / f"{i}.txt") for i in ids]


# ---------------------------------------------------------------------------------------------
# models

def default_lite_onnx() -> Path | None:
    path = REPO / "service" / "models" / "default.onnx"
    return path if path.is_file() else None


def default_int8_onnx() -> Path | None:
    for name in ("default.int8.onnx", "default_int8.onnx", "lite.int8.onnx"):
        path = REPO / "service" / "models" / name
        if path.is_file():
            return path
    others = sorted((REPO / "service" / "models").glob("*int8*.onnx"))
    return others[0] if others else None


def random_checkpoint(preset: str, seed: int = 0) -> Path:
    """A random-init checkpoint of a preset (cached): the same weights for torch and onnxruntime.

    The cache is checked against the preset as it is now (a sidecar ``.config.json``): when the model
    owner changes a preset, the checkpoint and everything exported from it are rebuilt."""
    from model.config import config_to_dict, get_preset

    cfg = get_preset(preset)
    wanted = json.dumps(config_to_dict(cfg), sort_keys=True)
    path = CACHE / "models" / f"{preset}_random_s{seed}.pt"
    sidecar = path.with_suffix(".config.json")
    if path.is_file() and sidecar.is_file() and sidecar.read_text() == wanted:
        return path
    import torch

    from model.stereo_rcnn import build_model

    if path.is_file() and not sidecar.is_file():
        # made before the sidecar existed: compare the stored config once
        stored = torch.load(path, map_location="cpu", weights_only=False).get("config", {})
        if json.dumps(stored, sort_keys=True) == wanted:
            sidecar.write_text(wanted)
            return path
    print(f"building random-weight {preset} checkpoint {path} (preset changed or not cached)", file=sys.stderr)
    torch.manual_seed(seed)
    model = build_model(cfg).eval()
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    torch.save({"model": model.state_dict(), "config": config_to_dict(cfg), "optimizer": None, "epoch": 0,
                "step": 0, "uncertainty": {}, "metrics": {}}, tmp)
    tmp.replace(path)
    sidecar.write_text(wanted)
    return path


def random_onnx(preset: str, seed: int = 0) -> Path:
    """The ONNX export of :func:`random_checkpoint` (cached)."""
    path = CACHE / "models" / f"{preset}_random_s{seed}.onnx"
    ckpt = random_checkpoint(preset, seed)
    # stale when the checkpoint or the code that builds / exports the graph is newer
    sources = [ckpt, *(REPO / "model").glob("*.py"), *(REPO / "export").glob("*.py")]
    if path.is_file() and path.stat().st_mtime >= max(p.stat().st_mtime for p in sources):
        return path
    from export.onnx_export import export_checkpoint

    print(f"exporting random-weight {preset} to {path} (once; cached)", file=sys.stderr, flush=True)
    export_checkpoint(ckpt, path, name=f"stereo-rcnn-{preset}-random", version="random")
    return path


def int8_onnx(fp32_path: Path, calibration_count: int = 8) -> Path:
    """Static int8 of a float32 graph (cached next to the other bench models), calibrated on
    synthetic pairs resized by the graph's own input policy."""
    fp32_path = Path(fp32_path)
    out = CACHE / "models" / f"{fp32_path.stem}.int8.onnx"
    if out.is_file() and out.stat().st_mtime >= fp32_path.stat().st_mtime:
        return out
    from export.onnx_export import read_metadata
    from export.quantize import calibration_pairs, quantize_int8
    from geometry.detections import metadata_key
    from model.config import config_from_dict

    cfg = config_from_dict(json.loads(read_metadata(fp32_path)[metadata_key("config")]))
    data = synthetic_dataset(max(calibration_count, 8), seed=1)  # not the timed pairs (seed 0)
    print(f"quantising {fp32_path.name} to int8 (once; cached)", file=sys.stderr, flush=True)
    quantize_int8(fp32_path, out, calibration_pairs(data, cfg, calibration_count, progress=True))
    return out


def onnx_preset(path: Path) -> str:
    """The preset name stored in an ONNX file's metadata."""
    import onnxruntime as ort

    from geometry.detections import metadata_key

    meta = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"]).get_modelmeta().custom_metadata_map
    cfg = json.loads(meta.get(metadata_key("config"), "{}"))
    return str(cfg.get("preset") or cfg.get("name") or "unknown")


def onnx_is_random(path: Path) -> bool:
    """True for the random-weight graphs this harness exports (version "random")."""
    import onnx

    from geometry.detections import metadata_key

    proto = onnx.load(str(path), load_external_data=False)
    meta = {p.key: p.value for p in proto.metadata_props}
    return meta.get(metadata_key("version")) == "random"


# ---------------------------------------------------------------------------------------------
# a real server

def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class Server:
    """``stereo-rcnn serve`` in a subprocess (own process group) on a free loopback port.

    Use as a context manager; on exit the process group is terminated (SIGTERM, then SIGKILL after
    10 s), so uvicorn's worker processes go with it.
    """

    def __init__(self, model: Path, *, workers: int = 1, threads: int = 2, max_queue: int | None = None,
                 max_concurrent: int | None = None, ready_timeout_s: float = 180.0,
                 backend: str | None = None, log_format: str = "text", repo: Path = REPO) -> None:
        self.model = Path(model)
        self.repo = Path(repo)  # the code that serves: this checkout, or another revision's (bench/compare.py)
        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.args = [sys.executable, "-m", "stereo_rcnn", "serve", "--model", str(self.model), "--host", "127.0.0.1",
                     "--port", str(self.port), "--workers", str(workers), "--threads", str(threads),
                     "--log-level", "warning", "--log-format", log_format]
        if max_queue is not None:
            self.args += ["--max-queue", str(max_queue)]
        if max_concurrent is not None:
            self.args += ["--max-concurrent", str(max_concurrent)]
        if backend is not None:
            self.args += ["--backend", backend]
        self.workers = workers
        self.ready_timeout_s = ready_timeout_s
        self.proc: subprocess.Popen | None = None
        self.log_path = CACHE / "logs" / f"serve_{self.port}.log"

    def __enter__(self) -> "Server":
        import httpx

        self.log_path.parent.mkdir(parents=True, exist_ok=True)
        self._log = open(self.log_path, "wb")
        env = dict(os.environ, PYTHONPATH=str(self.repo) + os.pathsep + os.environ.get("PYTHONPATH", ""))
        self.proc = subprocess.Popen(self.args, cwd=self.repo, env=env, stdout=self._log, stderr=subprocess.STDOUT,
                                     start_new_session=True)
        deadline = time.monotonic() + self.ready_timeout_s
        ready_hits = 0
        with httpx.Client(timeout=5.0) as client:
            while time.monotonic() < deadline:
                if self.proc.poll() is not None:
                    self.__exit__(None, None, None)
                    raise RuntimeError(f"serve exited with {self.proc.returncode}; log: {self.log_path}")
                try:
                    if client.get(self.url + "/readyz").status_code == 200:
                        ready_hits += 1
                        # with several workers, each loads its own session: ask a few times
                        if ready_hits >= 3 * self.workers:
                            return self
                except httpx.HTTPError:
                    pass
                time.sleep(0.3)
        self.__exit__(None, None, None)
        raise RuntimeError(f"serve not ready after {self.ready_timeout_s} s; log: {self.log_path}")

    def __exit__(self, *exc) -> None:
        if self.proc is not None and self.proc.poll() is None:
            pgid = os.getpgid(self.proc.pid)
            os.killpg(pgid, signal.SIGTERM)
            try:
                self.proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                os.killpg(pgid, signal.SIGKILL)
                self.proc.wait()
            # uvicorn workers share the group; make sure none outlives the parent
            try:
                os.killpg(pgid, signal.SIGKILL)
            except ProcessLookupError:
                pass
        if getattr(self, "_log", None) is not None:
            self._log.close()
            self._log = None


def post_detect(client, url: str, pair_bytes: tuple[bytes, bytes, bytes], *, params: dict | None = None):
    """One POST /detect with the pair's encoded images and calib text; returns the httpx response."""
    left, right, calib = pair_bytes
    files = {"left": ("left.png", left, "image/png"), "right": ("right.png", right, "image/png"),
             "calib": ("calib.txt", calib, "text/plain")}
    return client.post(url + "/detect", files=files, params=params or {})


def pair_bytes(pair: Pair) -> tuple[bytes, bytes, bytes]:
    return pair.left_path.read_bytes(), pair.right_path.read_bytes(), pair.calib_path.read_bytes()
