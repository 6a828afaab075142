"""``--backend auto``: the fastest backend on this machine among those that keep the model's accuracy.

Candidates:

- ``onnxruntime`` (the float32 reference) and ``openvino-fp32`` (float32 on OpenVINO, when the
  ``openvino`` extra is installed): always, float32 is the arithmetic the model was scored in;
- the reduced-precision backends (``openvino-mixed``, ``openvino`` in bf16, ``onnxruntime-int8``):
  only where the model's metadata ``stereo_rcnn.backend_gate`` (written by
  ``stereo-rcnn gate-backends --record``) says the backend passed the accuracy gate, and the bf16
  ones only on a CPU with BF16 (AVX-512 BF16 or AMX): elsewhere OpenVINO runs them in f32, which is
  ``openvino-fp32`` again.

Each candidate is loaded and runs the network on the demo pair shipped in the package, at the
size the model's input policy gives a 1242x375 KITTI image (one warm-up, then
:data:`PROBE_RUNS` timed runs; the median). The fastest is kept, unless it is less than
:data:`MIN_GAIN` faster than ``onnxruntime`` (then the reference stays: a gain within the timing
noise is not worth another runtime); the others are released. ``/v1/model`` shows the choice
under ``backend.selection``: each candidate's median, and why the other backends were not
candidates.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable

import numpy as np

from geometry.detections import metadata_key
from service.inference.backends.base import Backend, BackendInfo, ModelError

AUTO = "auto"
GATE_META_KEY = metadata_key("backend_gate")
REFERENCE = "onnxruntime"
FP32_BACKENDS = ("onnxruntime", "openvino-fp32")
GATED_BACKENDS = ("openvino-mixed", "openvino", "onnxruntime-int8")
BF16_BACKENDS = ("openvino-mixed", "openvino")
PROBE_RUNS = 5
MIN_GAIN = 0.05  # the winner must be this much faster than the reference (a fraction of its time)

Loader = Callable[[str], Backend]


def gate_results(metadata: dict[str, str]) -> dict[str, dict]:
    """The model's recorded accuracy gate: backend name -> its entry (``passed``, ...); {} if none."""
    text = metadata.get(GATE_META_KEY)
    if not text:
        return {}
    try:
        gate = json.loads(text)
    except json.JSONDecodeError as exc:
        raise ModelError(f"metadata {GATE_META_KEY} is not JSON: {exc}") from None
    backends = gate.get("backends") if isinstance(gate, dict) else None
    if not isinstance(backends, dict):
        raise ModelError(f"metadata {GATE_META_KEY} has no 'backends' mapping")
    return {name: entry for name, entry in backends.items() if isinstance(entry, dict)}


def cpu_has_bf16() -> bool:
    """Whether OpenVINO reports BF16 for this CPU (False without OpenVINO)."""
    try:
        import openvino as ov
    except ImportError:
        return False
    return "BF16" in ov.Core().get_property("CPU", "OPTIMIZATION_CAPABILITIES")


def candidates(metadata: dict[str, str], bf16: bool) -> tuple[list[str], dict[str, str]]:
    """(backends to time, in order of preference at equal speed; backend -> why it is not one)."""
    gate = gate_results(metadata)
    chosen, skipped = list(FP32_BACKENDS), {}
    for name in GATED_BACKENDS:
        entry = gate.get(name)
        if entry is None:
            skipped[name] = "no accuracy gate recorded for this model"
        elif not entry.get("passed"):
            skipped[name] = f"failed the accuracy gate (worst drop {entry.get('worst_drop', float('nan')):.2f} points)"
        elif name in BF16_BACKENDS and not bf16:
            skipped[name] = "this CPU has no BF16"
        else:
            chosen.append(name)
    return chosen, skipped


def _probe_ms(backend: Backend, feeds: dict[str, np.ndarray]) -> float:
    names = list(backend.output_names)
    backend.run(feeds, names)  # warm-up: OpenVINO compiles this shape on its first run
    times = []
    for _ in range(PROBE_RUNS):
        t0 = time.perf_counter()
        backend.run(feeds, names)
        times.append((time.perf_counter() - t0) * 1e3)
    return float(np.median(times))


def select_backend(metadata: dict[str, str], load: Loader, feeds: dict[str, np.ndarray],
                   bf16: bool | None = None) -> Backend:
    """The fastest candidate (see the module), loaded by ``load(name)``, timed on ``feeds`` (the
    network inputs of the probe pair). Its ``info.details["selection"]`` records the choice."""
    names, skipped = candidates(metadata, cpu_has_bf16() if bf16 is None else bf16)
    timings: dict[str, float] = {}
    loaded: dict[str, Backend] = {}  # the reference and the fastest so far: the others are released
    for name in names:
        try:
            backend = load(name)
        except ModelError as exc:  # BackendUnavailable included: not installed, or cannot run this graph
            if name == REFERENCE:
                raise
            skipped[name] = str(exc)
            continue
        timings[name] = round(_probe_ms(backend, feeds), 1)
        loaded[name] = backend
        fastest = min(loaded, key=timings.__getitem__)
        loaded = {k: v for k, v in loaded.items() if k in (fastest, REFERENCE)}
    fastest = min(loaded, key=timings.__getitem__)
    if fastest != REFERENCE and timings[fastest] > (1 - MIN_GAIN) * timings[REFERENCE]:
        fastest, why = REFERENCE, f"no candidate at least {MIN_GAIN:.0%} faster than {REFERENCE}"
    else:
        why = "the fastest candidate on this machine"
    backend = loaded[fastest]
    selection = {"mode": AUTO, "reason": why, "network_ms": timings, "not_candidates": skipped}
    backend.info = BackendInfo(backend.info.name, backend.info.precision, backend.info.runtime, backend.info.file,
                               {**backend.info.details, "selection": selection})
    return backend


__all__ = ["AUTO", "GATE_META_KEY", "candidates", "gate_results", "select_backend"]
