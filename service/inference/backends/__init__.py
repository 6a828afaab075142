"""Inference backends behind one interface (:class:`service.inference.backends.base.Backend`).

=================== ===================================================================
``onnxruntime``      the float32 graph on onnxruntime's CPU provider: the reference, default
``onnxruntime-int8`` the model's int8 graph (``<stem>.int8.onnx``) on the same provider
``openvino``         the same ONNX file on OpenVINO (optional extra): bf16 where the CPU
                     supports it, fp32 elsewhere
``openvino-mixed``   OpenVINO, bf16 up to the RoI pooling and fp32 heads (the graph split in two)
``openvino-fp32``    OpenVINO forced to fp32
``auto``             the fastest of these on this machine that keeps the model's accuracy
                     (:mod:`service.inference.backends.auto`)
=================== ===================================================================

:func:`load_backend` picks the class by name; the runtimes are imported only when their backend
is chosen, so an install without openvino serves the onnxruntime backends unchanged.
"""

from __future__ import annotations

from pathlib import Path

from service.inference.backends.base import Backend, BackendInfo, BackendOptions, BackendUnavailable, ModelError

DEFAULT_BACKEND = "onnxruntime"
BACKENDS = ("onnxruntime", "onnxruntime-int8", "openvino", "openvino-mixed", "openvino-fp32", "auto")


def load_backend(name: str, path: Path, data: bytes, metadata: dict[str, str],
                 options: BackendOptions) -> Backend:
    """Load ``path`` (its bytes ``data`` and metadata already read) on backend ``name``."""
    if name == "onnxruntime":
        from service.inference.backends.onnxruntime import OnnxRuntimeBackend

        return OnnxRuntimeBackend(path, data, options)
    if name == "onnxruntime-int8":
        from service.inference.backends.onnxruntime import OnnxRuntimeInt8Backend

        int8_path, int8_data = OnnxRuntimeInt8Backend.resolve(path, data, metadata)
        return OnnxRuntimeInt8Backend(int8_path, int8_data, options)
    if name.startswith("openvino"):
        from service.inference.backends.openvino import OPENVINO_BACKENDS

        if name in OPENVINO_BACKENDS:
            return OPENVINO_BACKENDS[name](path, data, options, metadata)
    raise ModelError(f"unknown backend {name!r}; choose one of {', '.join(BACKENDS)}")


__all__ = ["BACKENDS", "DEFAULT_BACKEND", "Backend", "BackendInfo", "BackendOptions", "BackendUnavailable",
           "ModelError", "load_backend"]
