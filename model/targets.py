"""Training targets of one frame from its KITTI labels and calib (numpy; KITTI and synthetic data
alike). The keys are those of :mod:`model.structures` (both views), in original image pixels.

Rules (documented choices):

- Classes: objects whose type is in ``classes`` (default ``("Car",)``) are targets, label =
  1-based index. ``Van`` objects and ``DontCare`` regions become **ignored regions** (neither
  positives nor negatives); so do target-class objects that cannot be used: 2D box lower than
  ``min_height_px``, a corner of the 3D box within 0.1 m of a camera plane or behind it, or an
  empty right box. Other types (Pedestrian, Truck, ...) are plain background.
- Left box: the label's 2D box. Right box: the 3D box's 8 corners projected with P3 and clipped to
  the image, where each u edge is the label's left edge moved by the disparity of the projected
  box's same edge (``x_r = x_l + (u_P3 - u_P2)``, unclipped projections): for an unoccluded,
  untruncated car (label box = projected box) that is exactly the P3 projection; for an occluded or
  truncated one, whose label box covers only the visible part, the right box covers the same part
  (a full projection would be wider than the left box and give a negative disparity). v is taken
  from the left box (rectified images share rows; the head shares v/h).
- ``box_target="projected"`` (config ``box_target``) replaces both boxes by the 3D box's projection
  in each view (the 8 corners' u/v extent, v from the left view), clipped to the image: the box the
  3D estimator models. Amodal: an occluded car's box covers its hidden part. Only the box targets
  change; keypoints, boundaries and the ``usable`` rules stay those of the label boxes.
- ``projected_left`` / ``projected_right`` are those projections whatever ``box_target`` is (the
  targets of the second regressor of a ``box_target="both"`` model).
- Viewpoint per view: ``alpha = ry - arctan2(x_c, z_c)`` with ``(x_c, z_c)`` the location in that
  camera's own frame (its centre from P's last column), so that mirroring the pair maps the
  right view's alpha to ``pi - alpha`` of the new left view exactly.
- Keypoints per view (:func:`geometry.kitti.label_keypoints.view_keypoints`, the same function the
  oracle's measurements come from): the perspective keypoint, the bottom corner nearest to that
  camera's centre if its projection lies strictly inside the 2D box (more than 1 px from both
  edges), otherwise -1 (``keypoint_u`` 0); the boundary keypoints, the first and last visible pixel
  column of the 2D box once the columns covered by nearer Car/Van/Truck/Misc objects are removed.
"""

from __future__ import annotations

import numpy as np

from geometry.boxes3d import corners_from_boxes, wrap_angle
from geometry.calib import KittiCalib, RectifiedStereo, camera_offset
from geometry.kitti.label_keypoints import MIN_DEPTH_M, in_front, occluder_mask, view_keypoints
from geometry.kitti.labels import KittiObject
from geometry.pipeline.silhouette import label_right_box
from geometry.projection import project_boxes
from model.config import BOX_TARGETS

IGNORE_TYPES = ("Van", "DontCare")


def empty_targets() -> dict[str, np.ndarray]:
    f = np.float32
    return {"boxes_left": np.zeros((0, 4), f), "boxes_right": np.zeros((0, 4), f),
            "labels": np.zeros(0, np.int64), "dimensions": np.zeros((0, 3), f), "alpha": np.zeros(0, f),
            "alpha_right": np.zeros(0, f), "keypoint_corner": np.zeros(0, np.int64),
            "keypoint_u": np.zeros(0, f), "keypoint_corner_right": np.zeros(0, np.int64),
            "keypoint_u_right": np.zeros(0, f), "boundary_u": np.zeros((0, 2), f),
            "boundary_u_right": np.zeros((0, 2), f), "ignore_left": np.zeros((0, 4), f),
            "ignore_right": np.zeros((0, 4), f), "projected_left": np.zeros((0, 4), f),
            "projected_right": np.zeros((0, 4), f)}


def frame_targets(objects: list[KittiObject], calib: KittiCalib | RectifiedStereo, image_size: tuple[int, int], *,
                  classes: tuple[str, ...] = ("Car",), min_height_px: float = 0.0,
                  box_target: str = "label") -> dict[str, np.ndarray]:
    """Targets of one frame. ``image_size`` = (width, height) pixels of the left (and right) image.
    ``box_target``: "label" or "projected" (the rules above).

    Returns the dict of :mod:`model.structures` for both views (float32 / int64 arrays, original
    pixels); G = 0 when the frame has no usable object (callers skip such frames in training).
    """
    stereo = calib.stereo if isinstance(calib, KittiCalib) else calib
    width, height = int(image_size[0]), int(image_size[1])
    out = empty_targets()
    with3d = [o for o in objects if o.type != "DontCare"]
    dontcare = np.array([o.bbox for o in objects if o.type == "DontCare"], np.float64).reshape(-1, 4)
    if not with3d:
        out["ignore_left"] = dontcare.astype(np.float32)
        out["ignore_right"] = dontcare.astype(np.float32)
        return out
    types = np.array([o.type for o in with3d])
    bbox = np.array([o.bbox for o in with3d], np.float64).reshape(-1, 4)
    hwl = np.array([o.dimensions for o in with3d], np.float64).reshape(-1, 3)
    loc = np.array([o.location for o in with3d], np.float64).reshape(-1, 3)
    ry = np.array([o.rotation_y for o in with3d], np.float64)
    corners = corners_from_boxes(loc, hwl, ry)                          # (N, 8, 3) rect
    views = {}
    for name, P in (("left", stereo.P2), ("right", stereo.P3)):
        uvw = corners @ P[:, :3].T + P[:, 3]
        uv = uvw[..., :2] / np.where(uvw[..., 2:3] > MIN_DEPTH_M, uvw[..., 2:3], 1.0)
        loc_cam = loc + camera_offset(P)
        views[name] = {"P": P, "uv": uv, "depth_ok": in_front(P, corners),
                       "alpha": wrap_angle(ry - np.arctan2(loc_cam[:, 0], loc_cam[:, 2]))}
    right = label_right_box(bbox, views["left"]["uv"][..., 0], views["right"]["uv"][..., 0], width)
    boxes = {"left": bbox, "right": right}
    usable = (np.isin(types, classes) & views["left"]["depth_ok"] & views["right"]["depth_ok"]
              & (right[:, 2] - right[:, 0] > 1.0) & (bbox[:, 2] - bbox[:, 0] > 1.0)
              & (bbox[:, 3] - bbox[:, 1] >= max(min_height_px, 1.0)))
    ignored = ~usable & (np.isin(types, classes) | np.isin(types, IGNORE_TYPES))
    occluder = occluder_mask(types, corners, stereo)
    keep = np.flatnonzero(usable)
    cls_index = {c: i + 1 for i, c in enumerate(classes)}
    if box_target not in BOX_TARGETS:
        raise ValueError(f"box_target must be one of {', '.join(BOX_TARGETS)}, got {box_target!r}")
    # the same projections as diagnose's projected-box truth
    proj_left, proj_right = project_boxes(stereo, corners[keep], (width, height))
    out["projected_left"] = proj_left.astype(np.float32)
    out["projected_right"] = proj_right.astype(np.float32)
    box_left, box_right = (proj_left, proj_right) if box_target == "projected" else (bbox[keep], right[keep])
    out["boxes_left"] = box_left.astype(np.float32)
    out["boxes_right"] = box_right.astype(np.float32)
    out["labels"] = np.array([cls_index[t] for t in types[keep]], np.int64)
    out["dimensions"] = hwl[keep].astype(np.float32)
    for name, suffix in (("left", ""), ("right", "_right")):
        v = views[name]
        b = boxes[name]
        out["alpha" + suffix] = v["alpha"][keep].astype(np.float32)
        corner, u, boundary = view_keypoints(v["P"], corners[keep], loc[keep], b[keep], b[occluder], loc[occluder],
                                             width)
        out["keypoint_corner" + suffix] = corner
        out["keypoint_u" + suffix] = u.astype(np.float32)
        out["boundary_u" + suffix] = boundary.astype(np.float32)
    out["ignore_left"] = np.concatenate([bbox[ignored], dontcare]).astype(np.float32)
    # a DontCare region has no depth: its right-image position is unknown, the left box stands in
    out["ignore_right"] = np.concatenate([right[ignored], dontcare]).astype(np.float32)
    return out


def scale_targets(targets: dict[str, np.ndarray], scale_x: float, scale_y: float) -> dict[str, np.ndarray]:
    """Map the pixel fields to a resized image (u * scale_x, v * scale_y)."""
    box = np.array([scale_x, scale_y, scale_x, scale_y], np.float32)
    out = dict(targets)
    for k in ("boxes_left", "boxes_right", "ignore_left", "ignore_right", "projected_left", "projected_right"):
        out[k] = (targets[k] * box).astype(np.float32)
    for k in ("keypoint_u", "keypoint_u_right", "boundary_u", "boundary_u_right"):
        out[k] = (targets[k] * np.float32(scale_x)).astype(np.float32)
    return out
