"""OpenVINO on CPU (the optional ``openvino`` extra): bf16 where the CPU has it, fp32 elsewhere.

``openvino`` reads the same ONNX file as onnxruntime (OpenVINO's ONNX frontend, no conversion
step) and compiles it with ``INFERENCE_PRECISION_HINT`` bf16 when the CPU reports BF16 among its
optimisation capabilities (AVX-512 BF16 / AMX), f32 otherwise; ``openvino-fp32`` forces f32 (the
same runtime at the reference precision, for comparisons).

bf16 applies to the whole network: OpenVINO 2026.4's CPU plugin ignores the per-node
``disable_fp16_compression`` runtime info under a bf16 hint (its runtime model still runs the
marked RoIAlign and FullyConnected nodes in bf16, with bit-identical outputs), so the heads
cannot be kept in fp32 inside one compiled model. Its accuracy is gated like any other precision
(``bench/bench_backend_accuracy.py``, docs/BENCHMARKS.md).

An ``InferRequest`` serves one inference at a time, so the backend keeps a pool of them: a call
takes an idle one or creates one, and gives it back afterwards (concurrent calls are safe).
"""

from __future__ import annotations

import queue
from pathlib import Path

import numpy as np

from service.backends.base import BackendInfo, BackendOptions, BackendUnavailable, ModelError


def _import_openvino():
    try:
        import openvino as ov
    except ImportError:
        raise BackendUnavailable("backend openvino needs the openvino package: "
                                 "pip install 'stereo-rcnn[openvino]'") from None
    return ov


def _precision_label(hint) -> str:
    """OpenVINO's element type (``<Type: 'bfloat16'>``, ``f32``) as this project writes it."""
    text = str(hint).lower()
    for token, label in (("bf16", "bf16"), ("bfloat16", "bf16"), ("f32", "fp32"), ("float32", "fp32"),
                         ("f16", "fp16"), ("float16", "fp16")):
        if token in text:
            return label
    return text


class OpenVinoBackend:
    """One OpenVINO ``CompiledModel`` on the CPU device and a pool of its infer requests."""

    name = "openvino"
    force_fp32 = False

    def __init__(self, path: Path, data: bytes, options: BackendOptions, metadata: dict[str, str]) -> None:
        ov = _import_openvino()
        core = ov.Core()
        try:
            model = core.read_model(str(path))
        except Exception as exc:  # OpenVINO raises RuntimeError subclasses of its own
            raise ModelError(f"{path}: OpenVINO cannot read it: {str(exc).splitlines()[0]}") from None
        capabilities = core.get_property("CPU", "OPTIMIZATION_CAPABILITIES")
        bf16 = not self.force_fp32 and "BF16" in capabilities
        config = {"INFERENCE_PRECISION_HINT": "bf16" if bf16 else "f32",
                  "INFERENCE_NUM_THREADS": options.intra_op_threads,
                  "NUM_STREAMS": 1, "PERFORMANCE_HINT": "LATENCY"}
        try:
            self.compiled = core.compile_model(model, "CPU", config)
        except Exception as exc:
            raise ModelError(f"{path}: OpenVINO cannot compile it: {str(exc).splitlines()[0]}") from None
        self.input_names = [i.get_any_name() for i in self.compiled.inputs]
        self.output_names = [o.get_any_name() for o in self.compiled.outputs]
        self.metadata = metadata
        self._requests: queue.SimpleQueue = queue.SimpleQueue()
        label = _precision_label(self.compiled.get_property("INFERENCE_PRECISION_HINT"))
        self.info = BackendInfo(self.name, label, f"openvino {ov.__version__.split('-')[0]}", str(path),
                                {"device": "CPU", "threads": options.intra_op_threads,
                                 "cpu_capabilities": list(capabilities)})

    def run(self, feeds: dict[str, np.ndarray], outputs: list[str]) -> list[np.ndarray]:
        try:
            request = self._requests.get_nowait()
        except queue.Empty:
            request = self.compiled.create_infer_request()
        try:
            result = request.infer(feeds)
            by_name = {port.get_any_name(): value for port, value in result.items()}
            # copies: the request's output buffers are reused by its next inference
            return [np.array(by_name[name], copy=True) for name in outputs]
        finally:
            self._requests.put(request)


class OpenVinoFp32Backend(OpenVinoBackend):
    """OpenVINO forced to f32 (the reference precision on the same runtime)."""

    name = "openvino-fp32"
    force_fp32 = True
