"""How images enter the network: the model's ``stereo_rcnn.input_policy`` metadata, parsed and applied.

Resize by the policy's factor (the rule of :func:`geometry.pipeline.input_policy.resize_factor`, the
same as training's), pad bottom/right with zeros to ``pad_multiple``, and refuse an image that would
be smaller than the graph's ``MIN_INPUT_SIDE`` once resized and padded.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Any

import cv2
import numpy as np

from geometry.detections import MIN_INPUT_SIDE, metadata_key
from geometry.errors import GeometryError
from geometry.pipeline.input_policy import camera_scale, resize_factor
from service.inference.backends.base import ModelError

META_KEY = metadata_key("input_policy")


class InputSizeError(GeometryError):
    """An image too small for the network once resized per the input policy."""


@dataclass(frozen=True)
class InputPolicy:
    """How images enter the network (metadata ``stereo_rcnn.input_policy``).

    Resize by the fixed factor ``scale``, or so that the short side is ``short_side`` px (capped so
    that the long side is at most ``max_side``); then pad bottom/right with zeros to a multiple of
    ``pad_multiple``. ``color`` "RGB" or "BGR"; ``range`` (0, 255) or (0, 1).
    ``reference_focal_px``: with ``scale``, the factor is ``scale * reference_focal_px / fx`` for a
    camera of focal length ``fx`` (:meth:`for_camera` gives that camera's policy).
    """

    scale: float | None = None
    short_side: int | None = None
    max_side: int | None = None
    pad_multiple: int = 32
    color: str = "RGB"
    value_range: tuple[float, float] = (0.0, 255.0)
    reference_focal_px: float | None = None

    @classmethod
    def from_metadata(cls, meta: dict[str, Any]) -> "InputPolicy":
        try:
            rng = meta.get("range", [0, 255])
            policy = cls(scale=None if meta.get("scale") is None else float(meta["scale"]),
                         short_side=None if meta.get("short_side") is None else int(meta["short_side"]),
                         max_side=None if meta.get("max_side") is None else int(meta["max_side"]),
                         pad_multiple=1 if meta.get("pad_multiple") is None else int(meta["pad_multiple"]),
                         color=str(meta.get("color", "RGB")).upper(),
                         value_range=(float(rng[0]), float(rng[1])),
                         reference_focal_px=(None if meta.get("reference_focal_px") is None
                                             else float(meta["reference_focal_px"])))
        except (TypeError, ValueError, IndexError, KeyError) as exc:
            raise ModelError(f"malformed {META_KEY} {meta!r}: {exc}") from None
        if policy.color not in ("RGB", "BGR") or policy.pad_multiple < 1:
            raise ModelError(f"unsupported {META_KEY} {meta!r}")
        if policy.scale is not None and not policy.scale > 0:
            raise ModelError(f"input_policy scale must be positive, got {policy.scale}")
        if policy.reference_focal_px is not None and not (policy.scale is not None and policy.reference_focal_px > 0):
            raise ModelError(f"input_policy reference_focal_px needs a scale and must be positive: {meta!r}")
        return policy

    def public(self) -> dict[str, Any]:
        """The ``input_policy`` of the /v1/model document."""
        return {"scale": self.scale, "short_side": self.short_side, "max_side": self.max_side,
                "pad_multiple": self.pad_multiple, "color": self.color, "range": list(self.value_range),
                "reference_focal_px": self.reference_focal_px}

    def for_camera(self, focal_px: float) -> "InputPolicy":
        """The policy of a camera of focal length ``focal_px``: a fixed factor (itself when the
        policy does not depend on the camera)."""
        if self.reference_focal_px is None:
            return self
        return replace(self, scale=camera_scale(self.scale, self.reference_focal_px, focal_px), reference_focal_px=None)

    def resize_factor(self, width: int, height: int) -> float:
        """The factor applied to a (width, height) image (same rule as ``model.config``)."""
        if self.reference_focal_px is not None:
            raise ValueError("this input policy depends on the camera: use for_camera(focal_px) first")
        return resize_factor(width, height, scale=self.scale, short_side=self.short_side, max_side=self.max_side)

    def resized_size(self, width: int, height: int) -> tuple[int, int]:
        """(width, height) of the resized image before padding."""
        s = self.resize_factor(width, height)
        return max(1, int(round(width * s))), max(1, int(round(height * s)))

    def padded_size(self, width: int, height: int) -> tuple[int, int]:
        """(width, height) after padding a resized image of (width, height)."""
        m = self.pad_multiple
        return -(-width // m) * m, -(-height // m) * m

    def check_size(self, width: int, height: int) -> None:
        """Raise :class:`InputSizeError` unless a (width, height) image makes a valid network input."""
        pad_w, pad_h = self.padded_size(*self.resized_size(width, height))
        if min(pad_w, pad_h) < MIN_INPUT_SIDE:
            raise InputSizeError(
                f"{width}x{height} is too small for this model: resized and padded it is {pad_w}x{pad_h}, "
                f"the network needs at least {MIN_INPUT_SIDE} px on each side")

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
