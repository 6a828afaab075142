"""Limits that OpenCV's image decoders read from the environment, once, when ``cv2`` is imported.

``OPENCV_IO_MAX_IMAGE_PIXELS`` / ``_WIDTH`` / ``_HEIGHT`` make ``cv2.imdecode`` refuse, from the
decoder's *own* header (libpng's IHDR, libjpeg's frame), any image over the limits before it
allocates the pixels: a backstop that does not depend on this service's header walk agreeing with
the decoder. OpenCV reads them into static variables at import, so they must be in ``os.environ``
before the first ``import cv2`` of the process: ``service/__init__.py`` sets them (from
``STEREO_RCNN_MAX_PIXELS`` / ``STEREO_RCNN_MAX_SIDE`` or the defaults) and ``stereo-rcnn serve``
sets them again from its command line before it imports the app. No ``cv2`` import here.
"""

from __future__ import annotations

import os
import sys

DEFAULT_MAX_PIXELS = 16_000_000
DEFAULT_MAX_SIDE = 8192
_VARS = ("OPENCV_IO_MAX_IMAGE_PIXELS", "OPENCV_IO_MAX_IMAGE_WIDTH", "OPENCV_IO_MAX_IMAGE_HEIGHT")


_APPLIED: tuple[int, int] | None = None  # what the decoders enforce, once known


def cv2_loaded() -> bool:
    return "cv2" in sys.modules


def decoder_env_vars(max_pixels: int, max_side: int) -> dict[str, str]:
    """The environment variables that give OpenCV's decoders these limits (this process's, or a
    replica's on another node)."""
    return dict(zip(_VARS, (str(int(max_pixels)), str(int(max_side)), str(int(max_side)))))


def set_decoder_limits(max_pixels: int, max_side: int, *, override: bool = True) -> bool:
    """Export the limits for OpenCV; False when ``cv2`` is already imported (then they do not apply)."""
    global _APPLIED
    for name, value in decoder_env_vars(max_pixels, max_side).items():
        if override or name not in os.environ:
            os.environ[name] = value
    if cv2_loaded():
        return False
    _APPLIED = (_env_int(_VARS[0], 1 << 30), _env_int(_VARS[1], 1 << 20))
    return True


def applied_limits() -> tuple[int, int] | None:
    """(max pixels, max side) that OpenCV's decoders enforce in this process; None if unknown
    (``cv2`` was imported before this package, so OpenCV's own defaults, 2**30 pixels, apply)."""
    return _APPLIED


def _env_int(name: str, default: int) -> int:
    try:
        return int(os.environ.get(name, default))
    except ValueError:
        return default  # the settings class reports the bad value with its own message


def set_defaults_from_env() -> None:
    """At package import: the limits of ``STEREO_RCNN_MAX_PIXELS`` / ``_MAX_SIDE`` unless already set."""
    set_decoder_limits(_env_int("STEREO_RCNN_MAX_PIXELS", DEFAULT_MAX_PIXELS),
                       _env_int("STEREO_RCNN_MAX_SIDE", DEFAULT_MAX_SIDE), override=False)
