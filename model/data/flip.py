"""Stereo flip augmentation (numpy): mirror both images and swap the views.

Mirroring the world (x -> -x) turns the old right camera into the new left one: the new left image
is the mirrored old right image, and vice versa, so the new pair is again a rectified stereo pair
with the right camera on the right. Pixel centres sit at integer u (KITTI's convention), so
pixel column ``c`` becomes ``W - 1 - c`` and any ``u`` maps to ``u' = (W - 1) - u``.

- boxes: new left = mirror of the old right box, new right = mirror of the old left box;
- viewpoint: ``alpha' = pi - alpha`` of the other view (both defined in their own camera frames);
- perspective keypoint: ``u' = (W - 1) - u`` of the other view, corner index through ``(1, 0, 3, 2)``
  (mirroring swaps the object's left and right sides: ``(sx, sz) -> (sx, -sz)``);
- boundary keypoints: ``(W - 1 - right, W - 1 - left)`` of the other view;
- calib: ``P2' = M P3``, ``P3' = M P2`` with ``M`` the pixel mirror; the principal point becomes
  ``W - 1 - cx`` and the baseline is unchanged.

Applying :func:`flip_sample` twice gives back the original sample exactly.
"""

from __future__ import annotations

import numpy as np

from geometry.boxes3d import wrap_angle
from geometry.pipeline.flip import flipped_pair, mirror_boxes

CORNER_MIRROR = np.array([1, 0, 3, 2], dtype=np.int64)


def mirror_projection(P: np.ndarray, width: int) -> np.ndarray:
    """(3, 4) projection matrix -> the one giving ``u' = (W - 1) - u`` for the mirrored point (-x, y, z)."""
    P = np.asarray(P, np.float64)
    out = P.copy()
    m = width - 1.0
    # u' = m - (fx x + cx z + p03) / (z + tz) = (fx (-x) + (m - cx) z + m tz - p03) / (z + tz)
    out[0, 2] = m * P[2, 2] - P[0, 2]
    out[0, 3] = m * P[2, 3] - P[0, 3]
    return out


def flip_calib(P2: np.ndarray, P3: np.ndarray, width: int) -> tuple[np.ndarray, np.ndarray]:
    """The (P2, P3) of the flipped pair."""
    return mirror_projection(P3, width), mirror_projection(P2, width)


def flip_targets(targets: dict[str, np.ndarray], width: int) -> dict[str, np.ndarray]:
    """Targets of the flipped pair (see the module docstring); keys of :mod:`model.structures`."""
    t = targets
    out = dict(t)
    out["boxes_left"] = mirror_boxes(t["boxes_right"], width)
    out["boxes_right"] = mirror_boxes(t["boxes_left"], width)
    out["ignore_left"] = mirror_boxes(t["ignore_right"], width)
    out["ignore_right"] = mirror_boxes(t["ignore_left"], width)
    out["projected_left"] = mirror_boxes(t["projected_right"], width)
    out["projected_right"] = mirror_boxes(t["projected_left"], width)
    out["alpha"] = wrap_angle(np.pi - t["alpha_right"]).astype(np.float32)
    out["alpha_right"] = wrap_angle(np.pi - t["alpha"]).astype(np.float32)
    for dst, src in (("", "_right"), ("_right", "")):
        corner = t["keypoint_corner" + src]
        valid = corner >= 0
        out["keypoint_corner" + dst] = np.where(valid, CORNER_MIRROR[np.clip(corner, 0, 3)], -1).astype(np.int64)
        out["keypoint_u" + dst] = np.where(valid, (width - 1) - t["keypoint_u" + src], 0.0).astype(np.float32)
        bu = t["boundary_u" + src]
        out["boundary_u" + dst] = np.stack([(width - 1) - bu[:, 1], (width - 1) - bu[:, 0]],
                                           axis=1).astype(np.float32)
    return out


def flip_sample(sample: dict) -> dict:
    """A sample dict ``{"left": (H, W, 3), "right": (H, W, 3), "P2": (3, 4), "P3": (3, 4),
    "targets": {...}, ...}`` (original pixels) -> the flipped sample; other keys are copied."""
    width = sample["left"].shape[1]
    out = dict(sample)
    out["left"], out["right"] = flipped_pair(sample["left"], sample["right"])
    out["P2"], out["P3"] = flip_calib(sample["P2"], sample["P3"], width)
    out["targets"] = flip_targets(sample["targets"], width)
    out["flipped"] = not sample.get("flipped", False)
    return out
