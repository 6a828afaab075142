"""A training checkpoint to one ONNX graph (opset 18) with the preset in its metadata.

The graph (docs/CONTRACTS.md, "ONNX graph"): inputs ``left`` and ``right``, float32 (1, 3, H, W)
RGB 0-255 already resized and padded per the input policy, H and W dynamic; normalisation inside.
Outputs the final detections (after the score threshold and NMS), named and ordered as
``geometry.detections.OUTPUT_NAMES``, first dimension N (may be 0), in network-input pixels.
The ``stereo_rcnn`` custom ops become ONNX ``RoiAlign`` and ``NonMaxSuppression``
(export/onnx_ops.py); nothing else in the graph is custom.

Python API: :func:`export_model` (a model and its config), :func:`export_checkpoint` (a file),
:func:`build_metadata`, :func:`read_metadata`.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import onnx
import torch
from torch import Tensor, nn

from export.onnx_ops import CUSTOM_TRANSLATION_TABLE, ONNX_OPSET
from geometry.detections import INPUT_NAMES, METADATA_PREFIX, MIN_INPUT_SIDE, OUTPUT_NAMES, metadata_key
from geometry.errors import GeometryError
from geometry.pipeline.silhouette import fit_box_silhouette_folder
from geometry.version import __version__
from model.config import StereoRCNNConfig, config_to_dict
from model.config import replace as config_replace
from model.checkpoint import checkpoint_identity, load_checkpoint
from model.stereo_rcnn import StereoRCNN

# bump when the graph layout or the metadata written here changes
EXPORTER_VERSION = "4"  # 2: the keypoint_score output; 3: each RoI pooled on its own level only;
# 4: the official architecture's RoIs too (its graph was the only one still pooling on every level)
# the example pair traced by torch.export: any size works (H, W are dynamic); KITTI at 0.5
EXAMPLE_HW = (192, 640)


class ExportError(GeometryError):
    """A model that cannot be exported, or an output path that cannot be written."""


class DetectionGraph(nn.Module):
    """The exported function: (left, right) (1, 3, H, W) -> the detection tensors of image 0, those
    of ``OUTPUT_NAMES`` the model gives (``names``; an architecture without ``keypoint_score``
    exports the other nine)."""

    def __init__(self, model: StereoRCNN, names: tuple[str, ...] = OUTPUT_NAMES) -> None:
        super().__init__()
        self.model = model
        self.names = tuple(names)

    def forward(self, left: Tensor, right: Tensor) -> tuple[Tensor, ...]:
        detections, _ = self.model(left, right)
        return tuple(detections[0][name] for name in self.names)


def exporter_version() -> str:
    return (f"stereo-rcnn {__version__} exporter {EXPORTER_VERSION} "
            f"(torch {torch.__version__.split('+')[0]}, onnx opset {ONNX_OPSET})")


def build_metadata(cfg: StereoRCNNConfig, training: dict | None = None, *, name: str | None = None,
                   version: str | None = None) -> dict[str, str]:
    """The ``metadata_props`` of docs/CONTRACTS.md: key -> string (JSON where structured).

    ``training``: the checkpoint's ``{"epoch", "step", "metrics"}`` (empty for a fresh model).
    """
    training = dict(training or {})
    default = checkpoint_identity(cfg, training.get("step"))
    return {
        metadata_key("config"): json.dumps(config_to_dict(cfg)),
        metadata_key("classes"): json.dumps(list(cfg.classes)),
        metadata_key("input_policy"): json.dumps(cfg.input_policy),
        metadata_key("dimension_priors"): json.dumps(
            {c: [float(v) for v in p] for c, p in zip(cfg.classes, cfg.dimension_priors)}),
        metadata_key("box_silhouette"): json.dumps(
            {c: [float(v) for v in row] for c, row in zip(cfg.classes, cfg.silhouette_array())}),
        metadata_key("training"): json.dumps(training, default=float),
        metadata_key("exporter_version"): exporter_version(),
        metadata_key("name"): name or default["name"],
        metadata_key("version"): version or default["version"],
    }


def read_metadata(model_path: str | Path) -> dict[str, str]:
    """The ``stereo_rcnn.*`` metadata_props of an ONNX file (strings, as stored)."""
    proto = onnx.load(str(model_path), load_external_data=False)
    return {p.key: p.value for p in proto.metadata_props if p.key.startswith(METADATA_PREFIX)}


def set_metadata(model_path: str | Path, metadata: dict[str, str]) -> None:
    """Replace the ``stereo_rcnn.*`` metadata_props of an ONNX file in place."""
    proto = onnx.load(str(model_path))
    kept = [(p.key, p.value) for p in proto.metadata_props if not p.key.startswith(METADATA_PREFIX)]
    del proto.metadata_props[:]
    for key, value in kept + sorted(metadata.items()):
        proto.metadata_props.add(key=key, value=value)
    onnx.save(proto, str(model_path))


def _export_program(graph: DetectionGraph, example: tuple[Tensor, Tensor]) -> torch.export.ExportedProgram:
    # below 65 px the coarsest FPN level (stride 64) degenerates; the traced graph assumes more
    # (a model may ask for more: the official architecture's RoIAlign needs P5 >= 2 pixels)
    min_side = max(MIN_INPUT_SIDE, int(getattr(graph.model, "export_min_side", MIN_INPUT_SIDE)))
    height = torch.export.Dim("height", min=min_side, max=4096)
    width = torch.export.Dim("width", min=min_side, max=8192)
    dynamic = {"left": {2: height, 3: width}, "right": {2: height, 3: width}}
    errors = []
    # strict (dynamo) capture first: it copes with the int() of data-dependent sizes in the
    # eval path (len(StereoBoxes)), where the non-strict tracer stops; a model without such
    # int() (the official architecture) says so and skips the slower strict attempt
    for strict in ((False,) if getattr(graph.model, "export_non_strict", False) else (True, False)):
        try:
            return torch.export.export(graph, example, dynamic_shapes=dynamic, strict=strict)
        except Exception as exc:  # noqa: BLE001 - report both attempts together
            errors.append(f"strict={strict}: {type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}")
    raise ExportError("torch.export failed: " + " | ".join(errors))


def export_model(model: StereoRCNN, cfg: StereoRCNNConfig, out: str | Path, *, training: dict | None = None,
                 name: str | None = None, version: str | None = None) -> dict:
    """Export a model (any mode; exported in eval mode, on CPU) to ``out``.

    Returns ``{"path", "seconds", "bytes", "metadata"}``.
    """
    out = Path(out)
    if out.is_dir():
        raise ExportError(f"--out {out}: is a directory; give a file name such as model.onnx")
    out.parent.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    gen = torch.Generator().manual_seed(0)
    example = tuple(torch.rand((1, 3, *EXAMPLE_HW), generator=gen) * 255.0 for _ in INPUT_NAMES)
    model = model.cpu().eval()
    with torch.no_grad():
        given = model(*example)[0][0]
    names = tuple(n for n in OUTPUT_NAMES if n in given)
    graph = DetectionGraph(model, names).eval()
    with torch.no_grad():
        program = _export_program(graph, example)
    onnx_program = torch.onnx.export(
        program, example, dynamo=True, opset_version=ONNX_OPSET,
        custom_translation_table=CUSTOM_TRANSLATION_TABLE, input_names=list(INPUT_NAMES),
        output_names=list(names), optimize=True, verbose=False)
    tmp = out.with_name(out.name + ".tmp")
    onnx_program.save(str(tmp))
    metadata = build_metadata(cfg, training, name=name, version=version)
    set_metadata(tmp, metadata)
    _rename_dynamic_dims(tmp)
    onnx.checker.check_model(str(tmp))
    tmp.replace(out)
    return {"path": str(out), "seconds": time.perf_counter() - t0, "bytes": out.stat().st_size,
            "metadata": metadata}


def _rename_dynamic_dims(model_path: Path) -> None:
    """Name the inputs' dynamic axes ``height``/``width`` and the outputs' first axis ``num_detections``
    (the exporter's own names are symbolic expressions)."""
    proto = onnx.load(str(model_path))
    for value in proto.graph.input:
        dims = value.type.tensor_type.shape.dim
        if len(dims) == 4:
            dims[2].dim_param, dims[3].dim_param = "height", "width"
    for value in proto.graph.output:
        dims = value.type.tensor_type.shape.dim
        if len(dims) >= 1:
            dims[0].dim_param = "num_detections"
    onnx.save(proto, str(model_path))


def replace_silhouette(model: StereoRCNN, cfg: StereoRCNNConfig, silhouette: np.ndarray) -> StereoRCNNConfig:
    """``cfg`` with the (C, 4) box silhouette replaced; a projected-box model (config
    ``box_target="projected"``) narrows its outputs by the silhouette inside the graph, so its copy
    in ``model`` is replaced too: graph and metadata must hold the same one for the geometry to
    invert it exactly."""
    if model.roi_heads.maps_to_label_boxes:
        model.roi_heads.label_silhouette.copy_(torch.as_tensor(silhouette, dtype=torch.float32))
    return config_replace(cfg, box_silhouette=tuple(tuple(float(v) for v in row) for row in silhouette))


def export_checkpoint(checkpoint: str | Path, out: str | Path, *, name: str | None = None,
                      version: str | None = None, silhouette_data: str | Path | None = None,
                      silhouette_split: str = "train") -> tuple[dict, StereoRCNN, StereoRCNNConfig]:
    """Export a ``train`` checkpoint; returns (the :func:`export_model` record, model, config).

    silhouette_data: a KITTI-layout folder whose ``silhouette_split`` labels give the box silhouette
    instead of the checkpoint's (e.g. for a checkpoint made before ``train`` recorded it, or for
    imported weights); the record then has ``box_silhouette`` = {class: {"fractions", "labels"}}."""
    model, cfg, ckpt = load_checkpoint(checkpoint, device="cpu")
    fitted = None
    if silhouette_data is not None:
        silhouette, counts = fit_box_silhouette_folder(silhouette_data, silhouette_split, cfg.classes)
        cfg = replace_silhouette(model, cfg, silhouette)
        fitted = {c: {"fractions": [float(v) for v in row], "labels": int(n)}
                  for c, row, n in zip(cfg.classes, silhouette, counts)}
    training = {"epoch": ckpt.get("epoch"), "step": ckpt.get("step"), "metrics": ckpt.get("metrics") or {}}
    if ckpt.get("source"):
        # imported weights (import-official): the file they came from, so a served graph names them
        training["source"] = ckpt["source"]
    record = export_model(model, cfg, out, training=training, name=name, version=version)
    if fitted is not None:
        record["box_silhouette"] = fitted
    return record, model, cfg


__all__ = ["DetectionGraph", "ExportError", "EXPORTER_VERSION", "build_metadata",
           "read_metadata", "set_metadata", "export_model", "export_checkpoint", "exporter_version",
           "replace_silhouette"]
