"""The label_2 lines of a rendered left view (documented choices, KITTI's fields).

- ``bbox``: tight box of the object's visible pixel centres in the left image (x1 y1 x2 y2).
- ``truncated``: fraction of the object's own silhouette (its body rendered alone and sampled on
  a 48x48 grid over its projected 3D box) that falls outside the image, rounded up to 0.01 steps:
  an object whose own silhouette reaches the border while its 3D box crosses it has truncated
  >= 0.01, one whose box projects inside the image 0.
- ``occluded``: from the visible fraction of the object's own in-image pixels (rendered with and
  without the other objects): >= 0.95 -> 0, >= 0.5 -> 1, else 2.
- ``DontCare``: objects whose visible bbox is less than ``dontcare_min_height_px`` (25 px at
  full resolution, scaled with the image) high. Objects with no visible pixel get no line.
- alpha = ry - arctan2(x, z), rounded to 0.01.
"""

from __future__ import annotations

import numpy as np

from geometry.boxes3d import alpha_from_ry, corners_from_boxes
from geometry.kitti.labels import KittiObject
from geometry.synth.raycast import RayHits, camera_centre, cast_rays, ray_components, ray_directions
from geometry.synth.scenes import Scene
from geometry.synth.settings import SynthSettings
from geometry.synth.shapes import BodyShapes

def truncation_fractions(scene: Scene, shapes: BodyShapes, settings: SynthSettings,
                         own_border: np.ndarray) -> np.ndarray:
    """(N,) fraction of each object's own silhouette outside the left image (1 if wholly outside),
    rounded up to 0.01 steps. ``own_border``: (N,) bool, the object's own pixels touch the border."""
    n = scene.num_objects
    if n == 0:
        return np.zeros(0)
    w, h, g = settings.width, settings.height, settings.truncation_grid
    P = settings.P2
    corners = corners_from_boxes(scene.location, scene.dimensions, scene.rotation_y)
    uvw = corners @ P[:, :3].T + P[:, 3]
    uv = uvw[..., :2] / uvw[..., 2:3]
    lo, hi = uv.min(axis=1), uv.max(axis=1)  # (N, 2)
    frac = (np.arange(g) + 0.5) / g
    gu, gv = np.meshgrid(frac, frac)
    samples = lo[:, None, :] + (hi - lo)[:, None, :] * np.stack([gu.ravel(), gv.ravel()], -1)[None]
    samples = samples.reshape(-1, 2)  # (N*g*g, 2)
    ray_obj = np.repeat(np.arange(n), g * g)
    hits = cast_rays(camera_centre(P), ray_components(ray_directions(P, samples)), np.arange(samples.shape[0]),
                     ray_obj, shapes, settings)
    on_object = np.zeros(samples.shape[0], dtype=bool)
    on_object[hits.pair_ray] = True
    inside = ((samples[:, 0] >= -0.5) & (samples[:, 0] <= w - 0.5)
              & (samples[:, 1] >= -0.5) & (samples[:, 1] <= h - 0.5))
    total = np.bincount(ray_obj[on_object], minlength=n)
    kept = np.bincount(ray_obj[on_object & inside], minlength=n)
    frac_out = np.where(total > 0, 1.0 - kept / np.maximum(total, 1), 1.0)
    # a silhouette that reaches the border row or column and whose 3D box crosses the border is cut,
    # however thin the sliver the sampling grid saw (then at least 0.01, as written with 2 decimals)
    box_out = ((uv[..., 0] < -0.5) | (uv[..., 0] > w - 0.5) | (uv[..., 1] < -0.5) | (uv[..., 1] > h - 0.5)).any(axis=1)
    cut = (frac_out > 0) | (own_border & box_out)
    return np.where(cut, np.maximum(np.ceil(frac_out * 100.0 - 1e-9) / 100.0, 0.01), 0.0)


def own_touches_border(scene: Scene, hits: RayHits, settings: SynthSettings) -> np.ndarray:
    """(N,) bool: some pixel of the object's own silhouette (whatever is in front) is on the border."""
    w, h = settings.width, settings.height
    u, v = hits.pair_ray % w, hits.pair_ray // w
    edge = (u == 0) | (u == w - 1) | (v == 0) | (v == h - 1)
    return np.bincount(hits.pair_object[edge], minlength=scene.num_objects) > 0


def label_lines(scene: Scene, hits: RayHits, truncation: np.ndarray, settings: SynthSettings
                ) -> tuple[list[KittiObject], np.ndarray, np.ndarray]:
    """The left view's label lines, the scene object of each line, and (N,) visible fractions."""
    n = scene.num_objects
    w = settings.width
    # own pixels: every (pixel, object) the object's body covers, whatever is in front
    own_mask = np.zeros((n, hits.depth_m.size), dtype=bool)
    own_mask[hits.pair_object, hits.pair_ray] = True
    own = own_mask.sum(axis=1)
    pix = np.flatnonzero(hits.object_id >= 0)
    oid = hits.object_id[pix]
    visible = np.bincount(oid, minlength=n)
    vis_frac = np.where(own > 0, visible / np.maximum(own, 1), 0.0)
    # tight box of the visible pixels: which columns / rows each object occupies
    cols = np.zeros((n, w), dtype=bool)
    rows = np.zeros((n, settings.height), dtype=bool)
    cols[oid, pix % w] = True
    rows[oid, pix // w] = True
    x1, x2 = cols.argmax(axis=1), w - 1 - cols[:, ::-1].argmax(axis=1)
    y1, y2 = rows.argmax(axis=1), settings.height - 1 - rows[:, ::-1].argmax(axis=1)
    t0, t1 = settings.occlusion_visible_thresholds
    occlusion = np.where(vis_frac >= t0, 0, np.where(vis_frac >= t1, 1, 2))
    min_h = settings.dontcare_min_height_px * settings.image_scale
    alpha = np.round(alpha_from_ry(scene.rotation_y, scene.location[:, 0], scene.location[:, 2]), 2)
    labels: list[KittiObject] = []
    label_object = np.flatnonzero(visible > 0)
    for i in label_object:  # one KittiObject per labelled object: building the text records
        bbox = (float(x1[i]), float(y1[i]), float(x2[i]), float(y2[i]))
        if y2[i] - y1[i] < min_h:
            labels.append(KittiObject("DontCare", -1.0, -1, -10.0, bbox, (-1.0, -1.0, -1.0),
                                      (-1000.0, -1000.0, -1000.0), -10.0))
        else:
            labels.append(KittiObject(
                str(scene.types[i]), float(truncation[i]), int(occlusion[i]), float(alpha[i]), bbox,
                tuple(float(x) for x in scene.dimensions[i]), tuple(float(x) for x in scene.location[i]),
                float(scene.rotation_y[i])))
    return labels, label_object, vis_frac
