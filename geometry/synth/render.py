"""Rendering of a scene: both views, their labels and their per-pixel truth (a :class:`Frame`).

Textures are functions of the 3D surface point, so both views see the same texture at the same
surface point (the specular part is the only view-dependent term). The sensor noise of both views
is drawn from the scene's ``noise_seed``: the same scene gives the same bytes.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from geometry.boxes3d import corners_from_boxes
from geometry.calib import KittiCalib, RectifiedStereo
from geometry.kitti.labels import KittiObject
from geometry.synth.labelling import label_lines, own_touches_border, truncation_fractions
from geometry.synth.raycast import (RayHits, camera_centre, cast_rays, grid_directions, object_corners,
                                    project_rects, rect_pairs, scene_bodies)
from geometry.synth.scenes import Scene, sample_scene
from geometry.synth.settings import SynthError, SynthSettings
from geometry.synth.shading import shade, to_uint8
from geometry.synth.shapes import BodyShapes
from geometry.synth.textures import lattice_table

@dataclass
class ViewBuffers:
    """Per-pixel truth of one rendered view (pixel centres at integer coordinates).

    depth_m: (H, W) float32, depth along this camera's optical axis from its centre, metres;
    object_id: (H, W) int16, index into the scene's objects, ``GROUND_ID`` (-1) or ``WALL_ID`` (-2);
    face: (H, W) int8, ``2 * axis + (normal > 0)`` of the object face hit, -1 elsewhere;
    surface_xyz: (H, W, 3) float32, the hit point in the object frame (objects) or rect (ground, wall);
    xyz_in_rect: (H, W, 3) float32, the hit point in rect.
    """

    depth_m: np.ndarray
    object_id: np.ndarray
    face: np.ndarray
    surface_xyz: np.ndarray
    xyz_in_rect: np.ndarray


@dataclass
class Frame:
    """One rendered stereo pair with its labels and per-pixel truth.

    left, right: (H, W, 3) uint8 RGB; labels: label_2 lines (left image); label_object: (L,) int64,
    the scene object of each label line; visible_fraction, truncation: (N,) per scene object
    (truncation 1 and visible fraction 0 for objects outside the image); calib: what the calib file
    holds; stereo: the RectifiedStereo of P2/P3.
    """

    left: np.ndarray
    right: np.ndarray
    labels: list[KittiObject]
    label_object: np.ndarray
    calib: KittiCalib
    scene: Scene
    left_buffers: ViewBuffers
    right_buffers: ViewBuffers
    visible_fraction: np.ndarray
    truncation: np.ndarray

    @property
    def stereo(self) -> RectifiedStereo:
        return self.calib.stereo

    @property
    def depth_left(self) -> np.ndarray:
        return self.left_buffers.depth_m

    @property
    def depth_right(self) -> np.ndarray:
        return self.right_buffers.depth_m


def _render_view(scene: Scene, shapes: BodyShapes, settings: SynthSettings, P: np.ndarray) -> RayHits:
    w, h = settings.width, settings.height
    rects = project_rects(P, object_corners(scene), w, h)
    pair_ray, pair_obj = rect_pairs(rects, w)
    return cast_rays(camera_centre(P), grid_directions(P, w, h), pair_ray, pair_obj, shapes, settings)


def _buffers(hits: RayHits, w: int, h: int) -> ViewBuffers:
    return ViewBuffers(depth_m=hits.depth_m.reshape(h, w).astype(np.float32),
                       object_id=hits.object_id.reshape(h, w).astype(np.int16),
                       face=hits.face.reshape(h, w).astype(np.int8),
                       surface_xyz=hits.surface_xyz.reshape(h, w, 3).astype(np.float32),
                       xyz_in_rect=hits.xyz_in_rect.reshape(h, w, 3).astype(np.float32))


def _check_scene(scene: Scene, settings: SynthSettings) -> None:
    """Objects must be finite, positive in size, and wholly in front of both cameras."""
    n = scene.num_objects
    for name, arr, shape in (("location", scene.location, (n, 3)), ("dimensions", scene.dimensions, (n, 3)),
                             ("rotation_y", scene.rotation_y, (n,)), ("colour_rgb", scene.colour_rgb, (n, 3)),
                             ("texture_key", scene.texture_key, (n,)), ("types", scene.types, (n,))):
        if np.shape(arr) != shape:
            raise SynthError(f"scene.{name} has shape {np.shape(arr)}, expected {shape}")
    if not (np.all(np.isfinite(scene.location)) and np.all(np.isfinite(scene.dimensions))
            and np.all(np.isfinite(scene.rotation_y))):
        raise SynthError("scene objects must have finite locations, dimensions and yaws")
    if np.any(scene.dimensions <= 0):
        raise SynthError("scene objects must have positive dimensions")
    if n:
        corners = corners_from_boxes(scene.location, scene.dimensions, scene.rotation_y)
        for P in (settings.P2, settings.P3):
            if np.any(corners[..., 2] - camera_centre(P)[2] < 0.1):
                raise SynthError("every scene object must lie wholly in front of both cameras (depth >= 0.1 m)")


def render_scene(scene: Scene, settings: SynthSettings) -> Frame:
    """Render both views of ``scene``, its labels and its per-pixel buffers."""
    w, h = settings.width, settings.height
    _check_scene(scene, settings)
    shapes = scene_bodies(scene, settings.body)
    left_hits = _render_view(scene, shapes, settings, settings.P2)
    right_hits = _render_view(scene, shapes, settings, settings.P3)
    noise_rng = np.random.default_rng(scene.noise_seed)
    table = lattice_table()
    left = to_uint8(shade(scene, left_hits, table, camera_centre(settings.P2), shapes), scene.exposure,
                    settings.noise_sigma, noise_rng).reshape(h, w, 3)
    right = to_uint8(shade(scene, right_hits, table, camera_centre(settings.P3), shapes),
                     scene.exposure * scene.right_gain, settings.noise_sigma, noise_rng).reshape(h, w, 3)
    truncation = truncation_fractions(scene, shapes, settings, own_touches_border(scene, left_hits, settings))
    labels, label_object, vis_frac = label_lines(scene, left_hits, truncation, settings)
    return Frame(left=left, right=right, labels=labels, label_object=label_object, calib=settings.calib(),
                 scene=scene, left_buffers=_buffers(left_hits, w, h), right_buffers=_buffers(right_hits, w, h),
                 visible_fraction=vis_frac, truncation=truncation)


def render_frame(rng: np.random.Generator, settings: SynthSettings | None = None) -> Frame:
    """Draw a scene from ``rng`` and render it."""
    settings = settings or SynthSettings()
    return render_scene(sample_scene(rng, settings), settings)
