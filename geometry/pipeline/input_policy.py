"""The network's input resize rule, shared by training/prediction (model/) and serving (service/).

An image of ``width x height`` is resized by a fixed factor ``scale``, or so that its short side
becomes ``short_side`` (capped so that the long side stays <= ``max_side``); then padded to a
multiple of ``pad_multiple`` (docs/CONTRACTS.md, ``stereo_rcnn.input_policy``).

A policy with a ``reference_focal_px`` scales by the camera instead: each pair by
``scale * reference_focal_px / focal_px``, so that the network sees every camera at the focal length
``scale * reference_focal_px`` (objects of a given size and depth are equally large in its input,
whatever the lens and resolution). :func:`camera_scale` is that rule.
"""

from __future__ import annotations

import math


def resize_factor(width: int, height: int, *, scale: float | None, short_side: int | None,
                  max_side: int | None) -> float:
    """The factor by which a (width, height) image is resized before entering the network."""
    if scale is not None:
        return float(scale)
    if short_side is None:
        return 1.0
    s = short_side / min(width, height)
    if max_side is not None and s * max(width, height) > max_side:
        s = max_side / max(width, height)
    return float(s)


def camera_scale(scale: float, reference_focal_px: float | None, focal_px: float) -> float:
    """The resize factor of a camera of focal length ``focal_px`` (px): ``scale`` for a policy without
    a reference focal length, else ``scale * reference_focal_px / focal_px``."""
    if reference_focal_px is None:
        return float(scale)
    if not (math.isfinite(focal_px) and focal_px > 0):
        raise ValueError(f"the focal length must be a positive number of pixels, got {focal_px}")
    return float(scale) * float(reference_focal_px) / float(focal_px)
