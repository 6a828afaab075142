"""Exception types raised by the geometry package.

Each is a ``ValueError`` so that callers which do not care about the detail can catch one type;
the service maps them to HTTP 4xx responses and the CLI to exit code 2.
"""

from __future__ import annotations


class GeometryError(ValueError):
    """Base class of every error raised on bad input by the geometry package."""


class ShapeError(GeometryError):
    """An array has the wrong shape or dtype."""


class CalibrationError(GeometryError):
    """A calibration is malformed, incomplete or not a rectified stereo pair."""


class KittiFormatError(GeometryError):
    """A KITTI text file (calib or label) is malformed.

    The message always names the file, the line number (1-based) and the reason.
    """

    def __init__(self, source: str, line: int | None, reason: str) -> None:
        self.source = source
        self.line = line
        self.reason = reason
        where = f"{source}:{line}" if line is not None else source
        super().__init__(f"{where}: {reason}")


class UsageError(ValueError):
    """Bad command-line input that a subcommand detects after parsing (the dispatcher, like for any
    ``ValueError``, prints one line and exits with code 2)."""
