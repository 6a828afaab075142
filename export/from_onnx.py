"""Rebuild a weights-only checkpoint from a graph written by :mod:`export.onnx_export`.

What for: re-exporting a shipped model with a newer exporter (a faster graph, the same weights)
when its float32 training checkpoint is gone. The graph keeps everything needed: the config, the
classes and the training record in its metadata, and every weight, most of them as initializers
under their parameter names (``model.<name>``). The exporter folds each GroupNorm's affine
parameters into the ``Mul``/``Add`` after an ``InstanceNormalization``; they are found by following
the graph from the convolution the norm belongs to (``conv1 -> bn1``, ``downsample.0 ->
downsample.1``, the ResNet layout of :mod:`model.backbone`). Written for the GroupNorm presets
(``tiny``, ``lite``); for any other graph the parity check is what decides.

:func:`checkpoint_from_onnx` refuses (:class:`RebuildError`) a graph whose weights do not all come
back, and the caller must still check that the rebuilt model reproduces the graph
(``export.parity.check_parity``), as ``scripts/checkpoint_from_onnx.py`` does.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import onnx
import torch
from onnx import numpy_helper
from torch import nn

from geometry.detections import metadata_key
from model.config import StereoRCNNConfig, config_from_dict, config_to_dict
from model.stereo_rcnn import StereoRCNN, build_model

PARAM_PREFIX = "model."


class RebuildError(ValueError):
    """The graph's weights cannot be mapped back onto the network its metadata describes."""


def _constants(graph: onnx.GraphProto) -> dict[str, np.ndarray]:
    values = {t.name: numpy_helper.to_array(t) for t in graph.initializer}
    for node in graph.node:
        if node.op_type == "Constant":
            for attr in node.attribute:
                if attr.name == "value":
                    values[node.output[0]] = numpy_helper.to_array(attr.t)
    return values


def _conv_of_norm(norm_name: str) -> str:
    """The convolution a norm of :mod:`model.backbone` follows: ``...bn1 -> ...conv1``,
    ``...downsample.1 -> ...downsample.0``."""
    head, _, last = norm_name.rpartition(".")
    if last.startswith("bn"):
        return f"{head}.conv{last[2:]}"
    if head.endswith("downsample") and last == "1":
        return f"{head}.0"
    raise RebuildError(f"no convolution known for the norm {norm_name}")


def _consumers(graph: onnx.GraphProto) -> dict[str, list[onnx.NodeProto]]:
    """Value name -> the nodes that read it (a Conv's weight -> that Conv, an output -> the next nodes)."""
    out: dict[str, list[onnx.NodeProto]] = {}
    for node in graph.node:
        for name in node.input:
            out.setdefault(name, []).append(node)
    return out


def _norm_affine(consumers: dict[str, list[onnx.NodeProto]], values: dict[str, np.ndarray],
                 conv_weight: str) -> tuple[np.ndarray, np.ndarray]:
    """(gamma, beta) of the GroupNorm after the Conv whose weight is ``conv_weight``:
    Conv -> Reshape -> InstanceNormalization -> Reshape -> Mul(gamma) -> Add(beta)."""
    convs = [n for n in consumers.get(conv_weight, []) if n.op_type == "Conv" and len(n.input) > 1
             and n.input[1] == conv_weight]
    if len(convs) != 1:
        raise RebuildError(f"{len(convs)} Conv nodes use {conv_weight}")
    out, chain = convs[0].output[0], []
    for want in ("Reshape", "InstanceNormalization", "Reshape", "Mul", "Add"):
        nexts = [n for n in consumers.get(out, []) if n.op_type == want]
        if len(nexts) != 1:
            raise RebuildError(f"after {conv_weight}: expected one {want}, found "
                               f"{[n.op_type for n in consumers.get(out, [])]}")
        chain.append(nexts[0])
        out = nexts[0].output[0]
    affine = []
    for node, prev in ((chain[3], chain[2]), (chain[4], chain[3])):
        other = [name for name in node.input if name != prev.output[0]]
        if len(other) != 1 or other[0] not in values:
            raise RebuildError(f"after {conv_weight}: {node.op_type} has no constant operand")
        affine.append(values[other[0]].reshape(-1))
    return affine[0], affine[1]


def checkpoint_from_onnx(path: str | Path) -> tuple[StereoRCNN, StereoRCNNConfig, dict]:
    """(model in eval mode, its config, a checkpoint dict: ``model``, ``config``, ``step``,
    ``epoch``, ``metrics``, no optimizer) with the weights of the graph at ``path``, in the form of
    :func:`model.checkpoint.load_checkpoint`; raises :class:`RebuildError` if any weight is missing or
    does not fit."""
    try:
        proto = onnx.load(str(path))
    except Exception as exc:  # noqa: BLE001 - protobuf's decode errors share no base class with OSError
        raise RebuildError(f"{path}: not an ONNX file ({type(exc).__name__})") from None
    meta = {p.key: p.value for p in proto.metadata_props}
    if metadata_key("config") not in meta:
        raise RebuildError(f"{path}: no stereo_rcnn.config metadata (not written by stereo-rcnn export)")
    cfg = config_from_dict(json.loads(meta[metadata_key("config")]))
    training = json.loads(meta.get(metadata_key("training"), "{}"))
    model = build_model(cfg)
    values, consumers = _constants(proto.graph), _consumers(proto.graph)
    reference = model.state_dict()
    state = {}
    for name in reference:
        if PARAM_PREFIX + name in values:
            state[name] = values[PARAM_PREFIX + name]
    for norm_name, module in model.named_modules():
        if isinstance(module, nn.GroupNorm) and module.affine:
            gamma, beta = _norm_affine(consumers, values, PARAM_PREFIX + _conv_of_norm(norm_name) + ".weight")
            state[f"{norm_name}.weight"], state[f"{norm_name}.bias"] = gamma, beta
    # buffers the config determines (e.g. the pixel mean) are not weights: the fresh model's values stay
    parameters = dict(model.named_parameters())
    missing = [k for k in reference if k not in state and k in parameters]
    if missing:
        raise RebuildError(f"{path}: {len(missing)} weights not found in the graph, e.g. {missing[:3]}")
    for name, value in state.items():
        if tuple(value.shape) != tuple(reference[name].shape):
            raise RebuildError(f"{name}: graph has shape {tuple(value.shape)}, the network {tuple(reference[name].shape)}")
        reference[name] = torch.from_numpy(np.array(value, dtype=np.float32))
    model.load_state_dict(reference)
    ckpt = {"model": model.state_dict(), "config": config_to_dict(cfg), "optimizer": None,
            "step": training.get("step"), "epoch": training.get("epoch"), "metrics": training.get("metrics") or {},
            "source": {"file": Path(path).name, "sha256": hashlib.sha256(Path(path).read_bytes()).hexdigest(),
                       "name": meta.get(metadata_key("name")), "version": meta.get(metadata_key("version"))}}
    return model.eval(), cfg, ckpt


__all__ = ["RebuildError", "checkpoint_from_onnx"]
