"""Drawing of a /detect result: 3D boxes on the left image, and a bird's-eye view beside it.

Works from the JSON document (``corners`` in ``rect``, metres) so that a local run and a server's
answer are drawn the same way.
"""

from __future__ import annotations

from typing import Any

import cv2
import numpy as np

from geometry.calib import RectifiedStereo

# Box edges as corner index pairs: bottom ring 0-3, top ring 4-7, verticals (geometry.boxes3d order).
_EDGES = np.array([[0, 1], [1, 2], [2, 3], [3, 0], [4, 5], [5, 6], [6, 7], [7, 4],
                   [0, 4], [1, 5], [2, 6], [3, 7]])
_MIN_DEPTH_M = 0.1


def _colour(score: float) -> tuple[int, int, int]:
    """BGR from red (low score) to green (high score)."""
    s = float(np.clip(score, 0.0, 1.0))
    return (0, int(255 * s), int(255 * (1.0 - s)))


def draw_boxes_3d(left_rgb: np.ndarray, objects: list[dict[str, Any]], stereo: RectifiedStereo) -> np.ndarray:
    """(H, W, 3) uint8 RGB -> (H, W, 3) uint8 BGR with each object's 3D box projected into it."""
    canvas = np.ascontiguousarray(left_rgb[:, :, ::-1]).copy()
    for obj in objects:
        corners_in_rect = np.asarray(obj["corners"], dtype=np.float64)  # (8, 3)
        if corners_in_rect.shape != (8, 3) or not np.all(np.isfinite(corners_in_rect)):
            continue
        if np.any(corners_in_rect[:, 2] < _MIN_DEPTH_M):
            continue  # behind the camera: the projection would wrap around
        uv_left = stereo.project_left(corners_in_rect)  # (8, 2)
        lines = np.round(uv_left[_EDGES]).astype(np.int32)  # (12, 2, 2)
        colour = _colour(obj.get("score", 1.0))
        cv2.polylines(canvas, list(lines), isClosed=False, color=colour, thickness=2, lineType=cv2.LINE_AA)
        front = np.round(uv_left[[0, 1, 5, 4]]).astype(np.int32)  # the +x (heading) face, crossed
        cv2.line(canvas, tuple(front[0]), tuple(front[2]), colour, 1, cv2.LINE_AA)
        cv2.line(canvas, tuple(front[1]), tuple(front[3]), colour, 1, cv2.LINE_AA)
        x1, y1 = np.round(np.asarray(obj["box_left"][:2])).astype(int)
        label = f"{obj.get('class', '?')} {obj.get('score', 0):.2f} {obj['location'][2]:.1f}m"
        cv2.putText(canvas, label, (int(x1), max(int(y1) - 4, 10)), cv2.FONT_HERSHEY_SIMPLEX, 0.45, colour, 1,
                    cv2.LINE_AA)
    return canvas


def draw_birds_eye(objects: list[dict[str, Any]], height_px: int, *, width_px: int | None = None,
                   range_m: float | None = None) -> np.ndarray:
    """(height_px, width_px, 3) uint8 BGR top view: x right, z up, camera at the bottom centre.

    The range (metres of z shown) defaults to 40 m or the farthest object plus 10 %."""
    width_px = width_px or height_px
    zs = [o["location"][2] for o in objects if np.isfinite(o["location"][2])]
    range_m = range_m or max(40.0, 1.1 * max(zs, default=0.0))
    px_per_m = height_px / range_m
    canvas = np.full((height_px, width_px, 3), 32, dtype=np.uint8)

    def to_px(x_m: np.ndarray, z_m: np.ndarray) -> np.ndarray:
        return np.stack([width_px / 2 + x_m * px_per_m, height_px - z_m * px_per_m], axis=-1)

    for z in np.arange(10.0, range_m, 10.0):  # range rings every 10 m
        v = int(round(height_px - z * px_per_m))
        cv2.line(canvas, (0, v), (width_px - 1, v), (70, 70, 70), 1)
        cv2.putText(canvas, f"{z:.0f}m", (2, v - 2), cv2.FONT_HERSHEY_SIMPLEX, 0.35, (110, 110, 110), 1)
    cam = to_px(np.array(0.0), np.array(0.0)).round().astype(int)
    cv2.circle(canvas, (int(cam[0]), int(cam[1]) - 3), 3, (255, 255, 255), -1)
    for obj in objects:
        corners_in_rect = np.asarray(obj["corners"], dtype=np.float64)
        if corners_in_rect.shape != (8, 3) or not np.all(np.isfinite(corners_in_rect)):
            continue
        footprint = to_px(corners_in_rect[:4, 0], corners_in_rect[:4, 2]).round().astype(np.int32)  # (4, 2)
        colour = _colour(obj.get("score", 1.0))
        cv2.polylines(canvas, [footprint], isClosed=True, color=colour, thickness=2, lineType=cv2.LINE_AA)
        cv2.line(canvas, tuple(footprint[0]), tuple(footprint[1]), (255, 255, 255), 2)  # the front edge
    return canvas


def render(left_rgb: np.ndarray, document: dict[str, Any], stereo: RectifiedStereo) -> np.ndarray:
    """The left image with 3D boxes and the bird's-eye view beside it: (H, W + H, 3) uint8 BGR."""
    objects = document.get("objects", [])
    boxes = draw_boxes_3d(left_rgb, objects, stereo)
    bev = draw_birds_eye(objects, left_rgb.shape[0])
    return np.hstack([boxes, bev])


def render_png(left_rgb: np.ndarray, document: dict[str, Any], stereo: RectifiedStereo) -> bytes:
    """:func:`render` encoded as PNG bytes (``POST /detect?format=png``)."""
    ok, buf = cv2.imencode(".png", render(left_rgb, document, stereo))
    if not ok:  # pragma: no cover - OpenCV encodes any uint8 BGR image
        raise ValueError("cannot encode the picture as PNG")
    return buf.tobytes()


def write_visualization(path: str, left_rgb: np.ndarray, document: dict[str, Any], stereo: RectifiedStereo) -> None:
    image = render(left_rgb, document, stereo)
    if not cv2.imwrite(str(path), image):
        raise ValueError(f"cannot write {path} (unknown image extension or unwritable folder)")
