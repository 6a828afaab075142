"""Static int8 quantisation of an exported graph: the convolutions only, QDQ format.

``onnxruntime.quantization.quantize_static`` with ``op_types_to_quantize=["Conv"]`` inserts
QuantizeLinear/DequantizeLinear pairs around each Conv (weights per output channel, activations
per tensor, ranges calibrated by MinMax on real pairs); onnxruntime then runs those as int8
convolutions. Everything else (the FC heads, RoiAlign, NonMaxSuppression, box decoding) stays
float32, so the post-processing is unchanged and the metadata is carried over.

The calibration pairs come from a KITTI-layout folder (``training/image_2`` and ``image_3``) or
are rendered on the fly as synthetic scenes (:func:`synthetic_calibration_pairs`), resized and
padded by the model's own input policy, exactly as the graph sees them in service. The int8 graph
records the sha256 of the float32 file it was made from (``source_sha256``), which the service's
``onnxruntime-int8`` backend checks before it serves a ``<stem>.int8.onnx`` beside a model.
"""

from __future__ import annotations

import hashlib
import json
import shutil
import tempfile
from pathlib import Path

import numpy as np
from tqdm import tqdm

from export.onnx_export import ExportError, read_metadata, set_metadata
from geometry.detections import metadata_key
from geometry.kitti.dataset import KittiFolder
from model.config import StereoRCNNConfig, config_from_dict


class CalibrationDataError(ExportError):
    """Quantisation calibration data (the pairs int8 ranges are measured on) that cannot be used: a
    missing folder, no frames. Not :class:`geometry.errors.CalibrationError`, a camera calibration."""


def calibration_pairs(data: str | Path, cfg: StereoRCNNConfig, count: int, split: str | None = None,
                      progress: bool = False) -> list[dict[str, np.ndarray]]:
    """Up to ``count`` frames of a KITTI-layout folder as graph inputs ``{"left", "right"}``
    ((1, 3, h, w) float32 RGB 0-255, resized and padded per ``cfg``'s input policy).

    Frames are taken evenly spread over the split (all frames by default) so that calibration
    sees the whole range of the data, not its first scene.
    """
    from export.parity import network_inputs

    data = Path(data)
    if not data.exists():
        raise CalibrationDataError(f"--calibration-data {data}: no such folder")
    folder = KittiFolder(data)
    ids = folder.split_ids(split)
    if not ids:
        raise CalibrationDataError(f"--calibration-data {data}: no frames in training/image_2")
    if count < 1:
        raise CalibrationDataError(f"--calibration-count must be >= 1, got {count}")
    picks = np.unique(np.linspace(0, len(ids) - 1, num=min(count, len(ids))).round().astype(int))
    out = []
    for i in tqdm(picks, desc="calibration frames", disable=not progress):
        left, right = network_inputs(folder.read_left(ids[i]), folder.read_right(ids[i]), cfg,
                                     folder.calib(ids[i]).stereo.fx)
        out.append({"left": left, "right": right})
    return out


def synthetic_calibration_pairs(cfg: StereoRCNNConfig, count: int, seed: int = 1000,
                                progress: bool = False) -> list[dict[str, np.ndarray]]:
    """``count`` synthetic KITTI-sized scenes (:mod:`geometry.synth.render`, frame i of ``seed``) as graph
    inputs, like :func:`calibration_pairs`. The default seed is kept apart from the seeds the
    project's validation sets use, so calibration never sees a frame it is then scored on."""
    from export.parity import network_inputs
    from geometry.synth.render import render_frame
    from geometry.synth.settings import SynthSettings

    if count < 1:
        raise CalibrationDataError(f"--calibration-count must be >= 1, got {count}")
    out = []
    for i in tqdm(range(count), desc="calibration frames", disable=not progress):
        frame = render_frame(np.random.default_rng([seed, i]), SynthSettings())
        left, right = network_inputs(frame.left, frame.right, cfg, float(frame.calib.P2[0, 0]))
        out.append({"left": left, "right": right})
    return out


class _ListReader:
    """onnxruntime's CalibrationDataReader protocol over a list of input dicts."""

    def __init__(self, items: list[dict[str, np.ndarray]]) -> None:
        self._items = list(items)
        self._iter = iter(self._items)

    def get_next(self):
        return next(self._iter, None)

    def rewind(self) -> None:
        self._iter = iter(self._items)


def quantize_int8(fp32_path: str | Path, out_path: str | Path, calibration: list[dict[str, np.ndarray]]) -> dict:
    """Quantise the Conv layers of ``fp32_path`` into ``out_path`` (QDQ, int8 weights per channel,
    uint8 activations per tensor). Returns ``{"path", "bytes", "num_conv", "num_quantized_conv"}``."""
    import onnx
    from onnxruntime.quantization import CalibrationMethod, QuantFormat, QuantType, quantize_static

    if not calibration:
        raise CalibrationDataError("no calibration pairs")
    fp32_path, out_path = Path(fp32_path), Path(out_path)
    metadata = read_metadata(fp32_path)
    with tempfile.TemporaryDirectory(prefix="stereo_rcnn_quant_") as tmp:
        tmp_out = Path(tmp) / "int8.onnx"
        # uint8 activations with int8 weights (U8S8) is the combination onnxruntime's x86 int8
        # convolution kernels are fastest at
        quantize_static(
            str(fp32_path), str(tmp_out), _ListReader(calibration), quant_format=QuantFormat.QDQ,
            op_types_to_quantize=["Conv"], per_channel=True, activation_type=QuantType.QUInt8,
            weight_type=QuantType.QInt8, calibrate_method=CalibrationMethod.MinMax)
        meta = dict(metadata)
        meta[metadata_key("quantization")] = json.dumps(
            {"scheme": "static int8 QDQ", "op_types": ["Conv"], "per_channel": True,
             "activations": "uint8", "weights": "int8", "calibration_pairs": len(calibration),
             "calibrate_method": "MinMax",
             "source_sha256": hashlib.sha256(fp32_path.read_bytes()).hexdigest(), "source_file": fp32_path.name})
        set_metadata(tmp_out, meta)
        proto = onnx.load(str(tmp_out))
        out_path.parent.mkdir(parents=True, exist_ok=True)
        shutil.move(str(tmp_out), str(out_path))
    dequantized = {n.output[0] for n in proto.graph.node if n.op_type == "DequantizeLinear"}
    convs = [n for n in proto.graph.node if n.op_type == "Conv"]
    num_q = sum(1 for n in convs if n.input[0] in dequantized and n.input[1] in dequantized)
    return {"path": str(out_path), "bytes": out_path.stat().st_size, "num_conv": len(convs),
            "num_quantized_conv": num_q}


def quantize_model(model: str | Path, out: str | Path, *, calibration_data: str | Path | None = None,
                   calibration_split: str | None = None, calibration_count: int = 16,
                   seed: int = 1000) -> dict:
    """The int8 graph of an exported float32 graph ``model``, written to ``out``, with no checkpoint:
    the graph's own ``config`` metadata gives the input policy the calibration pairs are prepared
    with. Calibrates on ``calibration_count`` frames of the KITTI-layout folder
    ``calibration_data`` (its ``calibration_split``), or on as many synthetic scenes of ``seed``.

    Returns :func:`quantize_int8`'s record plus ``calibration_pairs`` (how many were used).
    """
    model = Path(model)
    meta = read_metadata(model)
    if metadata_key("quantization") in meta:
        raise ValueError(f"--model {model} is already quantised")
    config_key = metadata_key("config")
    try:
        cfg = config_from_dict(json.loads(meta[config_key]))
    except (KeyError, ValueError, TypeError) as exc:
        raise ValueError(f"--model {model}: no usable {config_key} metadata ({exc})") from None
    if calibration_data:
        calib = calibration_pairs(calibration_data, cfg, calibration_count, calibration_split, progress=True)
    elif calibration_split:
        raise CalibrationDataError("--calibration-split needs --calibration-data")
    else:
        calib = synthetic_calibration_pairs(cfg, calibration_count, seed, progress=True)
    return {**quantize_int8(model, out, calib), "calibration_pairs": len(calib)}


__all__ = ["CalibrationDataError", "calibration_pairs", "quantize_int8", "quantize_model",
           "synthetic_calibration_pairs"]
