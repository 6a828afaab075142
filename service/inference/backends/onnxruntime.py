"""onnxruntime on CPU: the float32 reference (``onnxruntime``) and the int8 graph (``onnxruntime-int8``).

``onnxruntime-int8`` runs the int8 graph that ``stereo-rcnn quantize`` (or ``export --quantize
int8``) made from the float32 model: the given file itself when its metadata says it is quantised,
else ``<stem>.int8.onnx`` beside it. The int8 graph records the sha256 of the float32 file it was
made from; a sibling made from another model (a replaced ``default.onnx``) is refused rather than
served, since it would answer with the old model's weights.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import onnxruntime as ort

from service.inference.backends.base import BackendInfo, BackendOptions, ModelError
from geometry.detections import metadata_key
from service.inference.backends.onnx_meta import model_metadata

QUANT_KEY = metadata_key("quantization")


def session_options(intra_op_threads: int, inter_op_threads: int, arena: bool = False) -> ort.SessionOptions:
    """CPU session options: fixed thread pools that sleep instead of spinning when idle, and by
    default no CPU memory arena (an arena keeps the largest request's peak for the process's life;
    without it resident memory returns near its baseline after a large pair, at no measured speed cost)."""
    so = ort.SessionOptions()
    so.enable_cpu_mem_arena = arena
    so.intra_op_num_threads = intra_op_threads
    so.inter_op_num_threads = inter_op_threads
    so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    # Spinning threads burn the cores that the decode, the geometry and other requests need.
    so.add_session_config_entry("session.intra_op.allow_spinning", "0")
    so.add_session_config_entry("session.inter_op.allow_spinning", "0")
    so.log_severity_level = 3
    return so


def int8_sibling(path: Path) -> Path:
    """Where the int8 graph of a float32 ``path`` lives: ``<stem>.int8.onnx`` beside it."""
    return path.with_name(path.stem + ".int8.onnx")


class OnnxRuntimeBackend:
    """One ``onnxruntime.InferenceSession`` on the CPU provider (its ``run`` is thread-safe)."""

    name = "onnxruntime"

    def __init__(self, path: Path, data: bytes, options: BackendOptions) -> None:
        try:
            self.session = ort.InferenceSession(
                data, session_options(options.intra_op_threads, options.inter_op_threads, options.arena),
                providers=["CPUExecutionProvider"])
        except Exception as exc:  # onnxruntime raises its own exception types on malformed files
            raise ModelError(f"{path}: onnxruntime cannot load it: {str(exc).splitlines()[0]}") from None
        self.input_names = [i.name for i in self.session.get_inputs()]
        self.output_names = [o.name for o in self.session.get_outputs()]
        self.metadata = dict(self.session.get_modelmeta().custom_metadata_map)
        quant = _quantization(self.metadata, path)
        self.info = BackendInfo(self.name, "int8" if quant else "fp32", f"onnxruntime {ort.__version__}",
                                str(path), {"provider": "CPUExecutionProvider",
                                            "threads": options.intra_op_threads})

    def run(self, feeds: dict[str, np.ndarray], outputs: list[str]) -> list[np.ndarray]:
        return self.session.run(outputs, feeds)


class OnnxRuntimeInt8Backend(OnnxRuntimeBackend):
    """The int8 graph of the given model on the onnxruntime CPU provider."""

    name = "onnxruntime-int8"

    @staticmethod
    def resolve(path: Path, data: bytes, metadata: dict[str, str]) -> tuple[Path, bytes]:
        """(file, bytes) of the int8 graph for the model ``path`` (whose metadata is given)."""
        if _quantization(metadata, path):
            return path, data
        sibling = int8_sibling(path)
        if not sibling.is_file():
            raise ModelError(f"backend onnxruntime-int8 needs the int8 graph of {path.name}: {sibling} does "
                             f"not exist (make it with `stereo-rcnn quantize --model {path}`)")
        int8 = sibling.read_bytes()
        quant = _quantization(model_metadata(int8, sibling), sibling)
        if not quant:
            raise ModelError(f"{sibling}: not an int8 graph (no {QUANT_KEY} metadata)")
        source = quant.get("source_sha256")
        if source != hashlib.sha256(data).hexdigest():
            raise ModelError(f"{sibling} was made from another model (source sha256 {source}), not from "
                             f"{path.name}: quantise it again with `stereo-rcnn quantize --model {path}`")
        return sibling, int8


def _quantization(metadata: dict[str, str], path: Path) -> dict | None:
    text = metadata.get(QUANT_KEY)
    if text is None:
        return None
    try:
        quant = json.loads(text)
    except json.JSONDecodeError as exc:
        raise ModelError(f"{path}: metadata {QUANT_KEY} is not JSON: {exc}") from None
    return quant if isinstance(quant, dict) else {"scheme": str(quant)}
