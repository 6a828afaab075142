"""Plausibility bounds on what leaves the geometry: a 3D box is reported only inside them.

The estimator always returns numbers; on a bad detection (a car cut by the border, a keypoint
on the wrong corner, a right box from another car) they can be anywhere, e.g. 1e8 m away. These
bounds are deliberately loose, so that they reject geometry that cannot be a car on the road,
not a merely inaccurate box:

- depth: ``min_depth_m <= z <= max_depth_m`` (the original implementation rejects z > 100 m);
- lateral position: the bottom centre lies inside the left camera's horizontal field of view
  (from ``cx``, ``fx`` and the image width), widened by ``lateral_margin_m`` on each side (a
  truncated car's centre may lie outside the image);
- height: the bottom centre's ``y`` lies within ``ground_tol_m + ground_tol_per_m * z`` of the
  ground-plane prior ``ground_y_m`` (KITTI's camera height, 1.65 m; the tolerance grows with
  depth for road slope); ``ground_y_m=None`` switches this off for cameras mounted otherwise;
- dimensions: each of h, w, l within ``dimension_ratio`` times the class prior.

:func:`implausible_reasons` returns one reason string per object, empty where plausible.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from geometry.calib import RectifiedStereo
from geometry.shapes import check_shape


@dataclass(frozen=True)
class PlausibilityBounds:
    """Bounds on a reported 3D box (metres unless said otherwise); see the module docstring."""

    min_depth_m: float = 1.0
    max_depth_m: float = 100.0
    lateral_margin_m: float = 4.0
    ground_y_m: float | None = 1.65
    ground_tol_m: float = 1.0
    ground_tol_per_m: float = 0.03
    dimension_ratio: tuple[float, float] = (0.5, 2.0)


_DIM_NAMES = ("height", "width", "length")


def implausible_reasons(location: np.ndarray, dimensions_hwl: np.ndarray, labels: np.ndarray,
                        stereo: RectifiedStereo, image_size: tuple[int, int],
                        dimension_priors: np.ndarray | None = None,
                        bounds: PlausibilityBounds = PlausibilityBounds()) -> np.ndarray:
    """(N,) str: why each box is implausible ("" where it is within the bounds; NaN fails).

    location: (N, 3) bottom centre in ``rect``, metres. dimensions_hwl: (N, 3) metres.
    labels: (N,) int, 1-based class index into ``dimension_priors`` (C, 3) h w l metres; without
    priors the dimensions are not checked. image_size: (W, H) of the left image.
    """
    loc = np.asarray(location, dtype=np.float64)
    check_shape(loc, ("N", 3), "location")
    n = loc.shape[0]
    hwl = np.asarray(dimensions_hwl, dtype=np.float64)
    check_shape(hwl, (n, 3), "dimensions_hwl")
    reason = np.full(n, "", dtype=object)

    def flag(mask: np.ndarray, text: np.ndarray) -> None:
        put = mask & (reason == "")
        reason[put] = text[put]

    x, y, z = loc[:, 0], loc[:, 1], loc[:, 2]
    flag(~np.all(np.isfinite(loc), axis=1), np.full(n, "non-finite location"))
    flag(~((z >= bounds.min_depth_m) & (z <= bounds.max_depth_m)),
         np.array([f"depth {v:.4g} m outside [{bounds.min_depth_m:g}, {bounds.max_depth_m:g}] m" for v in z]))
    # the left camera's centre and horizontal field of view, in rect
    centre = -stereo.left_translation
    width = float(image_size[0])
    depth = z - centre[2]
    lo = centre[0] + depth * (0.0 - stereo.cx) / stereo.fx
    hi = centre[0] + depth * (width - 1.0 - stereo.cx) / stereo.fx
    outside = np.maximum(lo - x, x - hi)
    flag(~(outside <= bounds.lateral_margin_m),
         np.array([f"bottom centre {v:.3g} m outside the field of view" for v in outside]))
    if bounds.ground_y_m is not None:
        tol = bounds.ground_tol_m + bounds.ground_tol_per_m * np.abs(z)
        dy = bounds.ground_y_m - y  # positive: above the ground (rect y points down)
        flag(~(np.abs(dy) <= tol),
             np.array([f"bottom {abs(d):.3g} m {'above' if d > 0 else 'below'} the ground-plane prior "
                       f"(y {bounds.ground_y_m:g} m, tolerance {t:.2g} m)" for d, t in zip(dy, tol)]))
    if dimension_priors is not None and n:
        priors = np.asarray(dimension_priors, dtype=np.float64).reshape(-1, 3)
        lab = np.asarray(labels, dtype=np.int64)
        check_shape(lab, (n,), "labels")
        known = (lab >= 1) & (lab <= priors.shape[0])
        prior = priors[np.clip(lab - 1, 0, priors.shape[0] - 1)]
        ratio = hwl / prior
        r_lo, r_hi = bounds.dimension_ratio
        bad = known[:, None] & ~((ratio >= r_lo) & (ratio <= r_hi))
        worst = np.argmax(np.where(bad, np.abs(np.log(np.where(ratio > 0, ratio, 1e-9))), -1.0), axis=1)
        text = np.array([f"{_DIM_NAMES[k]} {hwl[i, k]:.3g} m is {ratio[i, k]:.2g}x the class prior"
                         for i, k in enumerate(worst)])
        flag(bad.any(axis=1), text)
    return reason.astype(str)


__all__ = ["PlausibilityBounds", "implausible_reasons"]
