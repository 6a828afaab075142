"""Shape checks for array arguments, in the spirit of kornia's KORNIA_CHECK_SHAPE."""

from __future__ import annotations

from typing import Sequence

import numpy as np

from geometry.errors import ShapeError


def check_shape(arr: np.ndarray, spec: Sequence[int | str], name: str = "array") -> None:
    """Raise :class:`ShapeError` unless ``arr`` matches ``spec``.

    ``spec`` holds ints (exact sizes), names (any size, but one name means one size within the
    call) and at most one leading ``"*"`` (any number of leading dimensions, possibly none).
    Example: ``check_shape(xyz, ("*", "N", 3))``.
    """
    shape = np.shape(arr)
    spec = list(spec)
    if spec and spec[0] == "*":
        spec = spec[1:]
        if len(shape) < len(spec):
            raise ShapeError(f"{name}: expected at least {len(spec)} dims {tuple(spec)}, got {shape}")
        shape = shape[len(shape) - len(spec):]
    elif len(shape) != len(spec):
        raise ShapeError(f"{name}: expected shape {tuple(spec)}, got {shape}")
    bound: dict[str, int] = {}
    for size, want in zip(shape, spec):
        if isinstance(want, int):
            if size != want:
                raise ShapeError(f"{name}: expected shape {tuple(spec)}, got {np.shape(arr)}")
        elif want in bound and bound[want] != size:
            raise ShapeError(f"{name}: dimension {want!r} is {bound[want]} and {size} in {np.shape(arr)}")
        else:
            bound[want] = size
