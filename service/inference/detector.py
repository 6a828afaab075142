"""The detector: preprocess per the model's input policy, run, 3D boxes from geometry/.

One :class:`Detector` wraps one inference backend (:mod:`service.inference.backends`: onnxruntime fp32 by
default, its int8 graph, or OpenVINO; thread-safe ``run``; the service bounds concurrency
outside). Everything but the network is common to all backends. :meth:`Detector.detect` is the
whole /detect pipeline after decoding:

1. resize both images by the factor of the model's ``stereo_rcnn.input_policy`` and pad bottom/right
   with zeros to ``pad_multiple`` (:class:`InputPolicy`);
2. the network (ONNX outputs of docs/CONTRACTS.md, in network-input pixels);
3. :meth:`geometry.detections.Detections.rescaled` back to the submitted images' pixels, then
   :meth:`~geometry.detections.Detections.clipped` to them (the network clips to its padded input);
4. :func:`geometry.pipeline.objects3d.estimate_objects` (estimator, dense alignment, rectify, plausibility
   bounds with the model's ``dimension_priors``).

A graph without the optional ``keypoint_score`` output (exported before it existed) is served
without keypoint gating; ``/v1/model`` says which (``keypoint_gating``). A graph with the optional
``projected_boxes_*`` outputs (``box_target="both"``) hands those to the geometry; ``/v1/model``
lists a graph's ``outputs``.
"""

from __future__ import annotations

import hashlib
import json
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from service.inference.backends import DEFAULT_BACKEND, BackendInfo, BackendOptions, ModelError, load_backend
from service.inference.backends.onnxruntime import onnx_metadata, session_options
from geometry.calib import RectifiedStereo
from geometry.pipeline.confidence import META_KEY as CONFIDENCE_META_KEY, ConfidenceModel
from geometry.detections import OUTPUT_NAMES, REQUIRED_OUTPUT_NAMES, Detections
from geometry.errors import GeometryError, ShapeError
from geometry.pipeline.flip import flipped_pair, merge_flipped
from geometry.pipeline.input_policy import resize_factor
from geometry.pipeline.objects3d import Objects3D, estimate_objects
from geometry.pipeline.plausibility import PlausibilityBounds
from geometry.pipeline.silhouette import check_silhouette

__all__ = ["Detector", "DetectResult", "InputPolicy", "InputSizeError", "ModelError", "ModelInfo",
           "session_options"]

INPUT_NAMES = ("left", "right")
META_PREFIX = "stereo_rcnn."
# Smallest network-input side (after resize and padding) an exported graph accepts: below it the
# coarsest FPN level (stride 64) is empty (export.onnx_export.MIN_SIDE; not imported: no torch here).
MIN_INPUT_SIDE = 65


class InputSizeError(GeometryError):
    """An image too small for the network once resized per the input policy."""


@dataclass(frozen=True)
class InputPolicy:
    """How images enter the network (metadata ``stereo_rcnn.input_policy``).

    Resize by the fixed factor ``scale``, or so that the short side is ``short_side`` px (capped so
    that the long side is at most ``max_side``); then pad bottom/right with zeros to a multiple of
    ``pad_multiple``. ``color`` "RGB" or "BGR"; ``range`` (0, 255) or (0, 1).
    """

    scale: float | None = None
    short_side: int | None = None
    max_side: int | None = None
    pad_multiple: int = 32
    color: str = "RGB"
    value_range: tuple[float, float] = (0.0, 255.0)

    @classmethod
    def from_metadata(cls, meta: dict[str, Any]) -> "InputPolicy":
        try:
            rng = meta.get("range", [0, 255])
            policy = cls(scale=None if meta.get("scale") is None else float(meta["scale"]),
                         short_side=None if meta.get("short_side") is None else int(meta["short_side"]),
                         max_side=None if meta.get("max_side") is None else int(meta["max_side"]),
                         pad_multiple=1 if meta.get("pad_multiple") is None else int(meta["pad_multiple"]),
                         color=str(meta.get("color", "RGB")).upper(),
                         value_range=(float(rng[0]), float(rng[1])))
        except (TypeError, ValueError, IndexError, KeyError) as exc:
            raise ModelError(f"malformed stereo_rcnn.input_policy {meta!r}: {exc}") from None
        if policy.color not in ("RGB", "BGR") or policy.pad_multiple < 1:
            raise ModelError(f"unsupported stereo_rcnn.input_policy {meta!r}")
        if policy.scale is not None and not policy.scale > 0:
            raise ModelError(f"input_policy scale must be positive, got {policy.scale}")
        return policy

    def resize_factor(self, width: int, height: int) -> float:
        """The factor applied to a (width, height) image (same rule as ``model.config``)."""
        return resize_factor(width, height, scale=self.scale, short_side=self.short_side, max_side=self.max_side)

    def resized_size(self, width: int, height: int) -> tuple[int, int]:
        """(width, height) of the resized image before padding."""
        s = self.resize_factor(width, height)
        return max(1, int(round(width * s))), max(1, int(round(height * s)))

    def padded_size(self, width: int, height: int) -> tuple[int, int]:
        """(width, height) after padding a resized image of (width, height)."""
        m = self.pad_multiple
        return -(-width // m) * m, -(-height // m) * m

    def to_tensor(self, rgb: np.ndarray) -> np.ndarray:
        """(H, W, 3) uint8 RGB -> (1, 3, Hp, Wp) float32 network input (resized, padded)."""
        height, width = rgb.shape[:2]
        new_w, new_h = self.resized_size(width, height)
        if (new_w, new_h) != (width, height):
            # INTER_LINEAR like model.data.kitti.resize_pair: the pixels the network was trained on
            rgb = cv2.resize(rgb, (new_w, new_h), interpolation=cv2.INTER_LINEAR)
        pad_w, pad_h = self.padded_size(new_w, new_h)
        # One float32 canvas, three strided copies (uint8 -> float32 on the way). Writing each
        # channel from a cv2.split plane instead was not faster inside the pipeline (measured in
        # docs/BENCHMARKS.md), so the plain form stays.
        out = np.zeros((1, 3, pad_h, pad_w), dtype=np.float32)
        order = (2, 1, 0) if self.color == "BGR" else (0, 1, 2)
        for c_out, c_in in enumerate(order):
            out[0, c_out, :new_h, :new_w] = rgb[:, :, c_in]
        lo, hi = self.value_range
        if (lo, hi) != (0.0, 255.0):
            valid = out[0, :, :new_h, :new_w]
            valid *= (hi - lo) / 255.0
            valid += lo
        return out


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

    def silhouette_array(self) -> np.ndarray | None:
        """(C, 4) box silhouette per class in ``classes`` order (geometry/pipeline/silhouette.py), or None
        when the metadata has none (boxes are then taken as projected 3D boxes)."""
        if not self.box_silhouette:
            return None
        try:
            return check_silhouette([[float(v) for v in self.box_silhouette[c]] for c in self.classes], len(self.classes))
        except (KeyError, TypeError, ValueError, ShapeError) as exc:
            raise ModelError(f"{self.path}: metadata stereo_rcnn.box_silhouette is unusable ({exc})") from None

    def dimension_prior_array(self) -> np.ndarray | None:
        """(C, 3) h w l per class in ``classes`` order, or None when the metadata lacks one."""
        try:
            return np.array([[float(v) for v in self.dimension_priors[c]] for c in self.classes]).reshape(-1, 3)
        except (KeyError, TypeError, ValueError):
            return None

    def public(self) -> dict[str, Any]:
        """The /v1/model document."""
        pol = self.input_policy
        backend = self.backend.public() if self.backend is not None else None
        return {"backend": backend, "precision": backend["precision"] if backend else None, "name": self.name, "version": self.version, "preset": self.preset, "classes": self.classes,
                "input_policy": {"scale": pol.scale, "short_side": pol.short_side, "max_side": pol.max_side,
                                 "pad_multiple": pol.pad_multiple, "color": pol.color,
                                 "range": list(pol.value_range)},
                "dimension_priors": self.dimension_priors, "box_silhouette": self.box_silhouette or None,
                "confidence_3d": None if self.confidence_3d is None else
                {"target_iou": self.confidence_3d.target_iou, "fitted_on": self.confidence_3d.fitted_on},
                "config": self.config, "training": self.training,
                "exporter_version": self.exporter_version, "sha256": self.sha256,
                "size_bytes": self.size_bytes, "file": Path(self.path).name, "outputs": list(self.outputs),
                "keypoint_gating": "keypoint_score" in self.outputs}


def _json_meta(meta: dict[str, str], key: str, default: Any) -> Any:
    text = meta.get(META_PREFIX + key)
    if text is None:
        return default
    try:
        return json.loads(text)
    except json.JSONDecodeError as exc:
        raise ModelError(f"metadata {META_PREFIX + key} is not JSON: {exc}") from None


def model_info_from_metadata(path: Path, meta: dict[str, str], data: bytes,
                             backend: BackendInfo | None = None) -> ModelInfo:
    config = _json_meta(meta, "config", {})
    classes = _json_meta(meta, "classes", None)
    policy = _json_meta(meta, "input_policy", None)
    if not isinstance(classes, list) or not classes or not all(isinstance(c, str) for c in classes):
        raise ModelError(f"{path}: metadata stereo_rcnn.classes must be a non-empty JSON list of names")
    if not isinstance(policy, dict):
        raise ModelError(f"{path}: metadata stereo_rcnn.input_policy is missing")
    preset = str(config.get("preset") or config.get("name") or "unknown") if isinstance(config, dict) else "unknown"
    confidence = None
    if CONFIDENCE_META_KEY in meta:
        try:
            confidence = ConfidenceModel.from_json(meta[CONFIDENCE_META_KEY])
        except ValueError as exc:
            raise ModelError(f"{path}: metadata {CONFIDENCE_META_KEY} is unusable ({exc})") from None
    return ModelInfo(
        path=str(path), name=meta.get(META_PREFIX + "name", path.stem),
        version=meta.get(META_PREFIX + "version", "unknown"), preset=preset, classes=classes,
        input_policy=InputPolicy.from_metadata(policy),
        dimension_priors=_json_meta(meta, "dimension_priors", {}),
        box_silhouette=_json_meta(meta, "box_silhouette", {}),
        config=config if isinstance(config, dict) else {}, training=_json_meta(meta, "training", {}),
        exporter_version=meta.get(META_PREFIX + "exporter_version", "unknown"),
        sha256=hashlib.sha256(data).hexdigest(), size_bytes=len(data), metadata=dict(meta), backend=backend,
        confidence_3d=confidence)


@dataclass
class DetectResult:
    """One pair's result: detections and 3D objects in the submitted images' frame, stage times."""

    detections: Detections
    objects: Objects3D
    image_size: tuple[int, int]  # (width, height) of the submitted images
    timing_ms: dict[str, float]


class Detector:
    """One model on one backend, and its metadata. ``detect`` may be called from several threads."""

    def __init__(self, model_path: str | Path, *, intra_op_threads: int = 2, inter_op_threads: int = 1,
                 backend: str = DEFAULT_BACKEND, max_concurrent: int = 1, arena: bool = False,
                 static_shapes: int = BackendOptions.static_shapes, test_time_flip: bool = False) -> None:
        path = Path(model_path)
        # run the network on the flipped pair too and average the boxes (geometry.pipeline.flip.merge_flipped)
        self.test_time_flip = bool(test_time_flip)
        if not path.is_file():
            raise ModelError(f"model file not found: {path}")
        data = path.read_bytes()
        meta = onnx_metadata(data, path)
        options = BackendOptions(intra_op_threads, inter_op_threads, max_concurrent, arena, static_shapes)
        self.backend = load_backend(backend, path, data, meta, options)
        inputs, outputs = self.backend.input_names, self.backend.output_names
        if sorted(inputs) != sorted(INPUT_NAMES):
            raise ModelError(f"{path}: inputs must be {list(INPUT_NAMES)}, got {inputs}")
        missing = [n for n in REQUIRED_OUTPUT_NAMES if n not in outputs]
        if missing:
            raise ModelError(f"{path}: outputs lack {missing}")
        self.output_names = tuple(n for n in OUTPUT_NAMES if n in outputs)
        self.info = replace(model_info_from_metadata(path, meta, data, self.backend.info), outputs=self.output_names)
        self._dimension_priors = self.info.dimension_prior_array()  # parsed once, not per request
        self.silhouette = self.info.silhouette_array()  # checked once: a bad value fails at load, not per request

    @property
    def class_names(self) -> list[str]:
        return self.info.classes

    def check_input_size(self, width: int, height: int) -> None:
        """Raise :class:`InputSizeError` unless a (width, height) image makes a valid network input."""
        policy = self.info.input_policy
        pad_w, pad_h = policy.padded_size(*policy.resized_size(width, height))
        if min(pad_w, pad_h) < MIN_INPUT_SIDE:
            raise InputSizeError(
                f"{width}x{height} is too small for this model: resized and padded it is {pad_w}x{pad_h}, "
                f"the network needs at least {MIN_INPUT_SIDE} px on each side")

    def run_network(self, left_in: np.ndarray, right_in: np.ndarray) -> Detections:
        """Network inputs (1, 3, Hp, Wp) float32 -> Detections in network-input pixels."""
        values = self.backend.run({"left": left_in, "right": right_in}, list(self.output_names))
        return Detections.from_outputs(dict(zip(self.output_names, values)))

    def detect(self, left_rgb: np.ndarray, right_rgb: np.ndarray, stereo: RectifiedStereo, *,
               align: bool = True, score_threshold: float | None = None,
               bounds: PlausibilityBounds = PlausibilityBounds()) -> DetectResult:
        """The pipeline on one decoded pair.

        left_rgb, right_rgb: (H, W, 3) uint8 RGB, same size. stereo: the pair's calibration in the
        submitted images' pixels. bounds: what a reported 3D box must satisfy. Returns detections
        rescaled to those pixels and 3D objects in the calibration's ``rect`` frame.
        """
        if left_rgb.shape != right_rgb.shape:
            raise GeometryError(f"left {left_rgb.shape[1]}x{left_rgb.shape[0]} and right "
                                f"{right_rgb.shape[1]}x{right_rgb.shape[0]} differ in size")
        height, width = left_rgb.shape[:2]
        self.check_input_size(width, height)
        timing: dict[str, float] = {}
        t0 = time.perf_counter()
        policy = self.info.input_policy
        left_in = policy.to_tensor(left_rgb)
        right_in = policy.to_tensor(right_rgb)
        new_w, new_h = policy.resized_size(width, height)
        t1 = time.perf_counter()
        dets = self.run_network(left_in, right_in)
        flipped = (self.run_network(*(policy.to_tensor(image) for image in flipped_pair(left_rgb, right_rgb)))
                   if self.test_time_flip else None)
        t2 = time.perf_counter()
        dets = dets.rescaled(width / new_w, height / new_h).clipped(width, height)
        if flipped is not None:
            dets = merge_flipped(dets, flipped.rescaled(width / new_w, height / new_h).clipped(width, height), width)
        if score_threshold is not None and len(dets):
            dets = dets[dets.scores >= score_threshold]
        objects, geo_timing = run_geometry(dets, stereo, left_rgb, right_rgb, align=align,
                                           image_size=(width, height),
                                           dimension_priors=self._dimension_priors, bounds=bounds,
                                           silhouette=self.silhouette)
        t_geo = time.perf_counter()
        confidence = self.info.confidence_3d
        if confidence is not None and align and len(dets):
            # fitted on aligned results: without alignment its features mean something else
            objects = replace(objects, score_3d=confidence.predict(dets, objects, stereo, (width, height),
                                                                   self.silhouette))
        t3 = time.perf_counter()
        timing["preprocess"] = (t1 - t0) * 1e3
        timing["network"] = (t2 - t1) * 1e3
        timing.update(geo_timing if geo_timing else {"estimate": (t_geo - t2) * 1e3, "align": 0.0})
        timing["estimate"] += (t3 - t_geo) * 1e3  # the 3D confidence
        return DetectResult(dets, objects, (width, height), timing)


def run_geometry(dets: Detections, stereo: RectifiedStereo, left_rgb: np.ndarray, right_rgb: np.ndarray, *,
                 align: bool, image_size: tuple[int, int], dimension_priors: np.ndarray | None = None,
                 bounds: PlausibilityBounds = PlausibilityBounds(), silhouette: np.ndarray | None = None
                 ) -> tuple[Objects3D, dict[str, float]]:
    """:func:`geometry.pipeline.objects3d.estimate_objects` and its stage times in ms (estimate, align)."""
    objects = estimate_objects(dets, stereo, left_rgb, right_rgb, align=align, image_size=image_size,
                               dimension_priors=dimension_priors, bounds=bounds, silhouette=silhouette)
    return objects, dict(getattr(objects, "timing_ms", {}) or {})
