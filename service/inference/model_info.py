"""What the service knows about its model: the ONNX file's ``stereo_rcnn.*`` metadata, parsed.

:func:`model_info_from_metadata` turns the ``metadata_props`` (read by
:func:`service.inference.backends.onnx_meta.model_metadata`, without any runtime) into a
:class:`ModelInfo`: the classes, the input policy, the dimension priors, the box silhouette, the
fitted 3D confidence and what the /v1/model document shows.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from geometry.detections import REQUIRED_OUTPUT_NAMES, metadata_key
from geometry.errors import ShapeError
from geometry.pipeline.confidence import META_KEY as CONFIDENCE_META_KEY, ConfidenceModel
from geometry.pipeline.depth_interval import META_KEY as INTERVAL_META_KEY, DepthIntervalModel
from geometry.pipeline.silhouette import check_silhouette
from service.inference.backends.base import BackendInfo, ModelError
from service.inference.input_policy import InputPolicy


@dataclass(frozen=True)
class ModelInfo:
    """What the service knows about its model: the ONNX metadata, parsed."""

    path: str
    name: str
    version: str
    preset: str
    classes: list[str]
    input_policy: InputPolicy
    dimension_priors: dict[str, list[float]]
    config: dict[str, Any]
    training: dict[str, Any]
    exporter_version: str
    sha256: str
    size_bytes: int
    metadata: dict[str, str] = field(repr=False)
    backend: BackendInfo | None = None
    outputs: tuple[str, ...] = REQUIRED_OUTPUT_NAMES  # the contract outputs the graph has
    box_silhouette: dict[str, list[float]] = field(default_factory=dict)
    # the 3D confidence fitted for this model (geometry/pipeline/confidence.py), None when it has none
    confidence_3d: ConfidenceModel | None = None
    # the 90 % depth intervals fitted for this model (geometry/pipeline/depth_interval.py), None when it has none
    depth_interval: DepthIntervalModel | None = None

    def silhouette_array(self) -> np.ndarray | None:
        """(C, 4) box silhouette per class in ``classes`` order (geometry/pipeline/silhouette.py), or None
        when the metadata has none (boxes are then taken as projected 3D boxes)."""
        if not self.box_silhouette:
            return None
        try:
            return check_silhouette([[float(v) for v in self.box_silhouette[c]] for c in self.classes], len(self.classes))
        except (KeyError, TypeError, ValueError, ShapeError) as exc:
            raise ModelError(f"{self.path}: metadata {metadata_key('box_silhouette')} is unusable ({exc})") from None

    def dimension_prior_array(self) -> np.ndarray | None:
        """(C, 3) h w l per class in ``classes`` order, or None when the metadata lacks one."""
        try:
            return np.array([[float(v) for v in self.dimension_priors[c]] for c in self.classes]).reshape(-1, 3)
        except (KeyError, TypeError, ValueError):
            return None

    def public(self) -> dict[str, Any]:
        """The /v1/model document."""
        backend = self.backend.public() if self.backend is not None else None
        return {"backend": backend, "precision": backend["precision"] if backend else None, "name": self.name,
                "version": self.version, "preset": self.preset, "classes": self.classes,
                "input_policy": self.input_policy.public(),
                "dimension_priors": self.dimension_priors, "box_silhouette": self.box_silhouette or None,
                "confidence_3d": None if self.confidence_3d is None else
                {"target_iou": self.confidence_3d.target_iou, "fitted_on": self.confidence_3d.fitted_on,
                 "min_score_3d": self.confidence_3d.min_score_3d},
                "depth_interval": None if self.depth_interval is None else
                {"coverage": self.depth_interval.coverage, "fitted_on": self.depth_interval.fitted_on},
                "config": self.config, "training": self.training,
                "exporter_version": self.exporter_version, "sha256": self.sha256,
                "size_bytes": self.size_bytes, "file": Path(self.path).name, "outputs": list(self.outputs),
                "keypoint_gating": "keypoint_score" in self.outputs}


def _json_meta(meta: dict[str, str], name: str, default: Any) -> Any:
    key = metadata_key(name)
    text = meta.get(key)
    if text is None:
        return default
    try:
        return json.loads(text)
    except json.JSONDecodeError as exc:
        raise ModelError(f"metadata {key} is not JSON: {exc}") from None


def model_info_from_metadata(path: Path, meta: dict[str, str], data: bytes,
                             backend: BackendInfo | None = None) -> ModelInfo:
    """The :class:`ModelInfo` of the model file ``path`` (its bytes ``data``, its metadata ``meta``);
    :class:`ModelError` names the metadata that is missing or malformed."""
    config = _json_meta(meta, "config", {})
    classes = _json_meta(meta, "classes", None)
    policy = _json_meta(meta, "input_policy", None)
    if not isinstance(classes, list) or not classes or not all(isinstance(c, str) for c in classes):
        raise ModelError(f"{path}: metadata {metadata_key('classes')} must be a non-empty JSON list of names")
    if not isinstance(policy, dict):
        raise ModelError(f"{path}: metadata {metadata_key('input_policy')} is missing")
    preset = str(config.get("preset") or config.get("name") or "unknown") if isinstance(config, dict) else "unknown"
    confidence = None
    if CONFIDENCE_META_KEY in meta:
        try:
            confidence = ConfidenceModel.from_json(meta[CONFIDENCE_META_KEY])
        except ValueError as exc:
            raise ModelError(f"{path}: metadata {CONFIDENCE_META_KEY} is unusable ({exc})") from None
    intervals = None
    if INTERVAL_META_KEY in meta:
        try:
            intervals = DepthIntervalModel.from_json(meta[INTERVAL_META_KEY])
        except ValueError as exc:
            raise ModelError(f"{path}: metadata {INTERVAL_META_KEY} is unusable ({exc})") from None
    return ModelInfo(
        path=str(path), name=meta.get(metadata_key("name"), path.stem),
        version=meta.get(metadata_key("version"), "unknown"), preset=preset, classes=classes,
        input_policy=InputPolicy.from_metadata(policy),
        dimension_priors=_json_meta(meta, "dimension_priors", {}),
        box_silhouette=_json_meta(meta, "box_silhouette", {}),
        config=config if isinstance(config, dict) else {}, training=_json_meta(meta, "training", {}),
        exporter_version=meta.get(metadata_key("exporter_version"), "unknown"),
        sha256=hashlib.sha256(data).hexdigest(), size_bytes=len(data), metadata=dict(meta), backend=backend,
        confidence_3d=confidence, depth_interval=intervals)
