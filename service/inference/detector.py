"""The detector: preprocess per the model's input policy, run, 3D boxes from geometry/.

One :class:`Detector` wraps one inference backend (:mod:`service.inference.backends`: onnxruntime fp32 by
default, its int8 graph, or OpenVINO; thread-safe ``run``; the service bounds concurrency
outside). Everything but the network is common to all backends. :meth:`Detector.detect` is the
whole /detect pipeline after decoding:

1. resize both images by the factor of the model's ``stereo_rcnn.input_policy`` and pad bottom/right
   with zeros to ``pad_multiple`` (:class:`service.inference.input_policy.InputPolicy`);
2. the network (ONNX outputs of docs/CONTRACTS.md, in network-input pixels);
3. :meth:`geometry.detections.Detections.rescaled` back to the submitted images' pixels, then
   :meth:`~geometry.detections.Detections.clipped` to them (the network clips to its padded input);
4. :func:`geometry.pipeline.objects3d.estimate_objects` (estimator, dense alignment, rectify, plausibility
   bounds with the model's ``dimension_priors``).

A graph without the optional ``keypoint_score`` output (exported before it existed) is served
without keypoint gating; ``/v1/model`` says which (``keypoint_gating``). A graph with the optional
``projected_boxes_*`` outputs (``box_target="both"``) hands those to the geometry; ``/v1/model``
lists a graph's ``outputs``. The model's metadata is read and parsed before any runtime is
imported (:mod:`service.inference.model_info`); the backend's runtime is imported when it is chosen.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from geometry.calib import RectifiedStereo, read_calib
from geometry.detections import INPUT_NAMES, OUTPUT_NAMES, REQUIRED_OUTPUT_NAMES, Detections
from geometry.errors import GeometryError
from geometry.kitti.dataset import read_rgb
from geometry.pipeline.compiled import compile_all
from geometry.pipeline.depth_interval import network_fb
from geometry.pipeline.flip import flipped_pair, merge_flipped
from geometry.pipeline.objects3d import Objects3D, estimate_objects
from geometry.pipeline.plausibility import PlausibilityBounds
from service.inference.backends import DEFAULT_BACKEND, BackendOptions, ModelError, load_backend
from service.inference.backends.auto import AUTO, select_backend
from service.inference.backends.onnx_meta import model_metadata
from service.inference.model_info import ModelInfo, model_info_from_metadata
from service.settings import demo_dir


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
        meta = model_metadata(data, path)
        options = BackendOptions(intra_op_threads, inter_op_threads, max_concurrent, arena, static_shapes)
        info = model_info_from_metadata(path, meta, data)  # parsed (and the file hashed) once
        if backend == AUTO:
            self.backend = select_backend(meta, lambda name: load_backend(name, path, data, meta, options),
                                          _probe_feeds(info))
        else:
            self.backend = load_backend(backend, path, data, meta, options)
        inputs, outputs = self.backend.input_names, self.backend.output_names
        if sorted(inputs) != sorted(INPUT_NAMES):
            raise ModelError(f"{path}: inputs must be {list(INPUT_NAMES)}, got {inputs}")
        missing = [n for n in REQUIRED_OUTPUT_NAMES if n not in outputs]
        if missing:
            raise ModelError(f"{path}: outputs lack {missing}")
        self.output_names = tuple(n for n in OUTPUT_NAMES if n in outputs)
        self.info = replace(info, backend=self.backend.info, outputs=self.output_names)
        self._dimension_priors = self.info.dimension_prior_array()  # parsed once, not per request
        self.silhouette = self.info.silhouette_array()  # checked once: a bad value fails at load, not per request
        compile_all()  # the geometry's kernels ready before the first pair

    @property
    def class_names(self) -> list[str]:
        return self.info.classes

    def check_input_size(self, width: int, height: int, focal_px: float) -> None:
        """Raise :class:`~service.inference.input_policy.InputSizeError` unless a (width, height) image
        of a camera of focal length ``focal_px`` makes a valid network input for this model."""
        self.info.input_policy.for_camera(focal_px).check_size(width, height)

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
        self.check_input_size(width, height, stereo.fx)
        timing: dict[str, float] = {}
        t0 = time.perf_counter()
        policy = self.info.input_policy.for_camera(stereo.fx)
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
        if self.info.depth_interval is not None and align and len(dets):
            interval = self.info.depth_interval.interval(objects.location[:, 2], objects.score_3d,
                                                         network_fb(stereo, new_w / width))
            objects = replace(objects, depth_interval=np.where(objects.aligned[:, None], interval, np.nan))
        t3 = time.perf_counter()
        timing["preprocess"] = (t1 - t0) * 1e3
        timing["network"] = (t2 - t1) * 1e3
        timing.update(geo_timing if geo_timing else {"estimate": (t_geo - t2) * 1e3, "align": 0.0})
        timing["estimate"] += (t3 - t_geo) * 1e3  # the 3D confidence
        return DetectResult(dets, objects, (width, height), timing)


def _probe_feeds(info: ModelInfo) -> dict[str, np.ndarray]:
    """The network inputs of the demo pair shipped in the package (``--backend auto`` times the
    backends on them)."""
    demo = demo_dir()
    policy = info.input_policy.for_camera(read_calib(demo / "calib.txt").stereo.fx)
    return {side: policy.to_tensor(read_rgb(demo / f"{side}.png")) for side in ("left", "right")}


def run_geometry(dets: Detections, stereo: RectifiedStereo, left_rgb: np.ndarray, right_rgb: np.ndarray, *,
                 align: bool, image_size: tuple[int, int], dimension_priors: np.ndarray | None = None,
                 bounds: PlausibilityBounds = PlausibilityBounds(), silhouette: np.ndarray | None = None
                 ) -> tuple[Objects3D, dict[str, float]]:
    """:func:`geometry.pipeline.objects3d.estimate_objects` and its stage times in ms (estimate, align)."""
    objects = estimate_objects(dets, stereo, left_rgb, right_rgb, align=align, image_size=image_size,
                               dimension_priors=dimension_priors, bounds=bounds, silhouette=silhouette)
    return objects, dict(getattr(objects, "timing_ms", {}) or {})
