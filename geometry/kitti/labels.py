"""KITTI object label files (``label_2``) and result files, read and written.

A line holds 15 fields, or 16 with a score (result files)::

    type truncated occluded alpha x1 y1 x2 y2 h w l x y z rotation_y [score]

``DontCare`` lines are kept as objects of type ``DontCare``. Values are written with the shortest
decimal text that reads back to the same float, so ``read(write(objects)) == objects`` exactly.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np

from geometry.errors import KittiFormatError, ShapeError

KITTI_TYPES = ("Car", "Van", "Truck", "Pedestrian", "Person_sitting", "Cyclist", "Tram", "Misc", "DontCare")


@dataclass(frozen=True)
class KittiObject:
    """One line of a KITTI label or result file.

    bbox: (x1, y1, x2, y2) left-image pixels. dimensions: (h, w, l) metres. location: (x, y, z)
    bottom centre in ``rect`` (see :mod:`geometry.boxes3d`). Angles in radians.
    """

    type: str
    truncated: float
    occluded: int
    alpha: float
    bbox: tuple[float, float, float, float]
    dimensions: tuple[float, float, float]
    location: tuple[float, float, float]
    rotation_y: float
    score: float | None = None

    def __post_init__(self) -> None:
        # plain Python numbers whatever the caller passed (numpy scalars, arrays, lists), so that
        # objects compare with == and lines print the same
        for name, size in (("bbox", 4), ("dimensions", 3), ("location", 3)):
            values = tuple(float(v) for v in np.asarray(getattr(self, name), dtype=np.float64).reshape(-1))
            if len(values) != size:
                raise ShapeError(f"KittiObject.{name} needs {size} values, got {len(values)}")
            object.__setattr__(self, name, values)
        for name in ("truncated", "alpha", "rotation_y"):
            object.__setattr__(self, name, float(getattr(self, name)))
        if float(self.occluded) != int(self.occluded):
            raise ShapeError(f"KittiObject.occluded must be an integer, got {self.occluded!r}")
        object.__setattr__(self, "occluded", int(self.occluded))
        object.__setattr__(self, "type", str(self.type))
        if self.score is not None:
            object.__setattr__(self, "score", float(self.score))

    def to_line(self) -> str:
        fields = [self.type, _fmt(self.truncated), str(int(self.occluded)), _fmt(self.alpha),
                  *map(_fmt, self.bbox), *map(_fmt, self.dimensions), *map(_fmt, self.location),
                  _fmt(self.rotation_y)]
        if self.score is not None:
            fields.append(_fmt(self.score))
        return " ".join(fields)


def _fmt(value: float) -> str:
    return np.format_float_positional(float(value), unique=True, trim="-")


def parse_label_line(line: str, source: str = "<label>", lineno: int | None = None) -> KittiObject:
    parts = line.split()
    if len(parts) not in (15, 16):
        raise KittiFormatError(source, lineno, f"expected 15 or 16 fields, got {len(parts)}")
    name = parts[0]
    if name not in KITTI_TYPES:
        raise KittiFormatError(source, lineno, f"unknown object type {name!r}")
    try:
        nums = [float(p) for p in parts[1:]]
    except ValueError:
        raise KittiFormatError(source, lineno, "non-numeric field") from None
    if not all(np.isfinite(nums)):
        raise KittiFormatError(source, lineno, "non-finite field")
    occluded = nums[1]
    if occluded != int(occluded):
        raise KittiFormatError(source, lineno, f"occluded must be an integer, got {parts[2]!r}")
    return KittiObject(
        type=name, truncated=nums[0], occluded=int(occluded), alpha=nums[2],
        bbox=tuple(nums[3:7]), dimensions=tuple(nums[7:10]), location=tuple(nums[10:13]),
        rotation_y=nums[13], score=nums[14] if len(nums) == 15 else None)


def parse_labels(text: str, source: str = "<label>") -> list[KittiObject]:
    return [parse_label_line(line, source, lineno)
            for lineno, line in enumerate(text.splitlines(), start=1) if line.strip()]


def read_labels(path: str | Path) -> list[KittiObject]:
    path = Path(path)
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as exc:
        raise KittiFormatError(str(path), None, f"cannot read: {exc}") from None
    return parse_labels(text, str(path))


def format_labels(objects: Iterable[KittiObject]) -> str:
    lines = [obj.to_line() for obj in objects]
    return "".join(line + "\n" for line in lines)


def write_labels(path: str | Path, objects: Iterable[KittiObject]) -> None:
    """Write a label/result file; an empty list writes an empty file (KITTI's "no detection")."""
    Path(path).write_text(format_labels(objects))


def labels_to_arrays(objects: Sequence[KittiObject]) -> dict[str, np.ndarray]:
    """Stack objects into arrays: type (N,) str, truncated (N,), occluded (N,) int, alpha (N,),
    bbox (N, 4), dimensions (N, 3) h w l, location (N, 3), rotation_y (N,), score (N,) (nan if none)."""
    n = len(objects)
    return {
        "type": np.array([o.type for o in objects], dtype=object),
        "truncated": np.array([o.truncated for o in objects], dtype=np.float64),
        "occluded": np.array([o.occluded for o in objects], dtype=np.int64),
        "alpha": np.array([o.alpha for o in objects], dtype=np.float64),
        "bbox": np.array([o.bbox for o in objects], dtype=np.float64).reshape(n, 4),
        "dimensions": np.array([o.dimensions for o in objects], dtype=np.float64).reshape(n, 3),
        "location": np.array([o.location for o in objects], dtype=np.float64).reshape(n, 3),
        "rotation_y": np.array([o.rotation_y for o in objects], dtype=np.float64),
        "score": np.array([np.nan if o.score is None else o.score for o in objects], dtype=np.float64),
    }
