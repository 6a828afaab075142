"""The network's input resize rule, shared by training/prediction (model/) and serving (service/).

An image of ``width x height`` is resized by a fixed factor ``scale``, or so that its short side
becomes ``short_side`` (capped so that the long side stays <= ``max_side``); then padded to a
multiple of ``pad_multiple`` (docs/CONTRACTS.md, ``stereo_rcnn.input_policy``).
"""

from __future__ import annotations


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
