"""``Detections``: the network's per-object outputs as numpy arrays, one field per ONNX output.

Field names, dtypes and shapes (N objects, N may be 0); pixels are those of the images the
fields refer to (network input pixels straight out of the graph, submitted-image pixels after
:meth:`Detections.rescaled`):

- ``scores``          (N,)   float32, class probability
- ``labels``          (N,)   int64, 1-based index into the model's ``classes`` (0 is background)
- ``boxes_left``      (N, 4) float32, left image, x1 y1 x2 y2
- ``boxes_right``     (N, 4) float32, right image, x1 y1 x2 y2
- ``dimensions``      (N, 3) float32, h w l metres
- ``alpha``           (N,)   float32, viewpoint (observation angle) radians
- ``keypoint_u``      (N,)   float32, u of the perspective keypoint, left image
- ``keypoint_corner`` (N,)   int64, which bottom corner (0-3, :mod:`geometry.boxes3d` order)
- ``boundary_u``      (N, 2) float32, u of the left and right boundary keypoints, left image
- ``keypoint_score``  (N,)   float32, softmax probability of the perspective keypoint's (corner, bin),
  NaN where the model does not export it (graphs before this output: no keypoint gating then)
- ``projected_boxes_left`` / ``projected_boxes_right`` (N, 4) float32, the projected 3D boxes of a
  model with a second box regressor (config ``box_target="both"``), what the 3D estimator models;
  NaN for other models (the geometry then widens the label-style boxes by the box silhouette)

:meth:`Detections.clipped` clips the pixel fields to a submitted image; both the torch and the
onnxruntime path call it after :meth:`Detections.rescaled`, so that they report the same boxes.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np

from geometry.errors import ShapeError

OUTPUT_NAMES = ("scores", "labels", "boxes_left", "boxes_right", "dimensions", "alpha",
                "keypoint_u", "keypoint_corner", "boundary_u", "keypoint_score", "projected_boxes_left",
                "projected_boxes_right")
# Outputs a graph may lack (exported before they existed, or a model without that head); they read as NaN.
OPTIONAL_OUTPUT_NAMES = ("keypoint_score", "projected_boxes_left", "projected_boxes_right")
REQUIRED_OUTPUT_NAMES = tuple(n for n in OUTPUT_NAMES if n not in OPTIONAL_OUTPUT_NAMES)
_TRAILING = {"scores": (), "labels": (), "boxes_left": (4,), "boxes_right": (4,), "dimensions": (3,),
             "alpha": (), "keypoint_u": (), "keypoint_corner": (), "boundary_u": (2,), "keypoint_score": (),
             "projected_boxes_left": (4,), "projected_boxes_right": (4,)}
_DTYPES = {"labels": np.int64, "keypoint_corner": np.int64}
BOX_FIELDS = ("boxes_left", "boxes_right", "projected_boxes_left", "projected_boxes_right")

# The rest of the ONNX graph's contract (docs/CONTRACTS.md), shared by the exporter and the service:
INPUT_NAMES = ("left", "right")
# the smallest network-input side (after resize and padding) a graph is exported for and served
# with: below it the coarsest FPN level (stride 64) is empty
MIN_INPUT_SIDE = 65
# every metadata_props key the project writes starts with this (:func:`metadata_key`)
METADATA_PREFIX = "stereo_rcnn."


def metadata_key(name: str) -> str:
    """The ONNX metadata key of ``name`` (``"config"`` -> ``"stereo_rcnn.config"``)."""
    return METADATA_PREFIX + name


@dataclass(frozen=True)
class Detections:
    scores: np.ndarray
    labels: np.ndarray
    boxes_left: np.ndarray
    boxes_right: np.ndarray
    dimensions: np.ndarray
    alpha: np.ndarray
    keypoint_u: np.ndarray
    keypoint_corner: np.ndarray
    boundary_u: np.ndarray
    keypoint_score: np.ndarray | None = None  # None: unknown (NaN per row)
    projected_boxes_left: np.ndarray | None = None  # None: the model has no projected-box regressor (NaN)
    projected_boxes_right: np.ndarray | None = None

    def __post_init__(self) -> None:
        for name in OPTIONAL_OUTPUT_NAMES:
            if getattr(self, name) is None:
                object.__setattr__(self, name, np.full(np.shape(self.scores)[:1] + _TRAILING[name], np.nan))
        n = None
        for f in fields(self):
            arr = np.asarray(getattr(self, f.name), dtype=_DTYPES.get(f.name, np.float32))
            if arr.ndim == 0 or arr.shape[1:] != _TRAILING[f.name]:
                raise ShapeError(f"Detections.{f.name}: expected (N, {_TRAILING[f.name]}), got {arr.shape}")
            if n is None:
                n = arr.shape[0]
            elif arr.shape[0] != n:
                raise ShapeError(f"Detections.{f.name}: {arr.shape[0]} rows, other fields have {n}")
            object.__setattr__(self, f.name, arr)

    @classmethod
    def from_outputs(cls, outputs: dict[str, np.ndarray]) -> "Detections":
        """Build from a dict keyed by ONNX output name (extra keys ignored; optional ones may lack)."""
        missing = [k for k in REQUIRED_OUTPUT_NAMES if k not in outputs]
        if missing:
            raise ShapeError(f"model outputs lack {missing}")
        return cls(**{k: outputs[k] for k in OUTPUT_NAMES if k in outputs})

    @classmethod
    def empty(cls) -> "Detections":
        return cls(**{k: np.zeros((0, *_TRAILING[k])) for k in OUTPUT_NAMES})

    @classmethod
    def concatenate(cls, parts: list["Detections"]) -> "Detections":
        """The rows of ``parts`` in order, in one :class:`Detections` (empty for no parts)."""
        if not parts:
            return cls.empty()
        return cls(**{f.name: np.concatenate([getattr(p, f.name) for p in parts]) for f in fields(cls)})

    def __len__(self) -> int:
        return int(self.scores.shape[0])

    def __getitem__(self, index) -> "Detections":
        """Index every field at once (a boolean mask, an index array or a slice)."""
        return Detections(**{f.name: getattr(self, f.name)[index] for f in fields(self)})

    def rescaled(self, scale_x: float, scale_y: float) -> "Detections":
        """Map pixel fields to another image size: u' = u * scale_x, v' = v * scale_y."""
        box_scale = np.array([scale_x, scale_y, scale_x, scale_y], dtype=np.float32)
        return Detections(
            scores=self.scores, labels=self.labels,
            **{k: getattr(self, k) * box_scale for k in BOX_FIELDS},
            dimensions=self.dimensions, alpha=self.alpha,
            keypoint_u=self.keypoint_u * np.float32(scale_x), keypoint_corner=self.keypoint_corner,
            boundary_u=self.boundary_u * np.float32(scale_x), keypoint_score=self.keypoint_score)

    def clipped(self, width: int, height: int) -> "Detections":
        """Pixel fields clipped to a (width, height) image: u to [0, width - 1], v to [0, height - 1].

        The network clips to its padded input, which reaches past the submitted image by the
        padding and by the rounding of the resize; KITTI boxes end at ``width - 1``.
        """
        u_max, v_max = np.float32(width - 1), np.float32(height - 1)
        lim = np.array([u_max, v_max, u_max, v_max], dtype=np.float32)
        return Detections(
            scores=self.scores, labels=self.labels, **{k: np.clip(getattr(self, k), 0, lim) for k in BOX_FIELDS},
            dimensions=self.dimensions, alpha=self.alpha, keypoint_u=np.clip(self.keypoint_u, 0, u_max),
            keypoint_corner=self.keypoint_corner, boundary_u=np.clip(self.boundary_u, 0, u_max),
            keypoint_score=self.keypoint_score)
