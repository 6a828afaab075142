"""Shading of the synthetic world: the colour of each ray's hit point, and the sensor's 8-bit image.

Paint is smooth (weak texture) and specular: a reflection of the surroundings (Fresnel-weighted) and
the sun's highlight, which depend on the camera, so the two views of a car differ as real ones do;
glass, tyres, trim and the arches are dark. ``body="box"`` objects are matte and strongly textured
(the exact model of the dense alignment).
"""

from __future__ import annotations

import numpy as np

from geometry.synth.raycast import GROUND_ID, WALL_ID, RayHits
from geometry.synth.scenes import Scene
from geometry.synth.shapes import (CABIN_ROOF, PART_ARCH, PART_CABIN, PART_HULL, PART_WHEEL, TRIM_FACETS,
                                   BodyShapes)
from geometry.synth.textures import environment_radiance, fbm, ground_albedo, wall_albedo

# Unit vector towards the light, in rect (y down): from above, a little from the left and front.
_LIGHT_DIR = np.array([-0.35, -1.0, -0.45]) / np.linalg.norm([-0.35, -1.0, -0.45])
_AMBIENT = 0.38


def _ground_shadow(scene: Scene, xz: np.ndarray, reach_m: float = 2.0) -> np.ndarray:
    """(G, 2) ground points (x, z) -> (G,) float32 darkening in (0, 1] under and around the objects.

    A soft contact shadow, a function of the ground point only (so both views agree): 0.4 under a
    footprint, fading with the distance to it over ~0.5 m.
    """
    n = scene.num_objects
    out = np.ones(xz.shape[0], dtype=np.float32)
    if n == 0 or xz.shape[0] == 0:
        return out
    half_l, half_w = scene.dimensions[:, 2] / 2, scene.dimensions[:, 1] / 2
    radius = np.hypot(half_l, half_w) + reach_m
    # (ground point, object) pairs within reach, by a cheap box test first
    near = ((np.abs(xz[:, 0:1] - scene.location[None, :, 0]) < radius)
            & (np.abs(xz[:, 1:2] - scene.location[None, :, 2]) < radius))
    gi, oi = np.nonzero(near)
    if gi.size == 0:
        return out
    dx = xz[gi, 0] - scene.location[oi, 0]
    dz = xz[gi, 1] - scene.location[oi, 2]
    c, s = np.cos(scene.rotation_y[oi]), np.sin(scene.rotation_y[oi])
    lx, lz = c * dx - s * dz, s * dx + c * dz  # object frame
    dist = np.hypot(np.maximum(np.abs(lx) - half_l[oi], 0.0), np.maximum(np.abs(lz) - half_w[oi], 0.0))
    log_factor = np.log1p(-0.6 * np.exp(-dist / 0.5))
    return np.exp(np.bincount(gi, weights=log_factor, minlength=xz.shape[0])).astype(np.float32)


def _object_albedo(scene: Scene, hits: RayHits, om: np.ndarray, table: np.ndarray, shapes: BodyShapes
                   ) -> tuple[np.ndarray, np.ndarray]:
    """(K,) object rays -> (K, 3) float32 albedo and (K,) float32 reflectivity at normal incidence."""
    oid = hits.object_id[om]
    part = hits.part[om]
    facet = hits.face[om]
    p = hits.surface_xyz[om]
    c, s = np.cos(scene.rotation_y[oid]), np.sin(scene.rotation_y[oid])
    n_rect = hits.normal[om]
    n_obj = np.stack([c * n_rect[:, 0] - s * n_rect[:, 2], n_rect[:, 1], s * n_rect[:, 0] + c * n_rect[:, 2]], -1)
    axis = np.abs(n_obj).argmax(axis=1)
    # texture on the two object-frame coordinates across the surface's dominant normal
    uv_face = np.stack([np.where(axis == 0, p[:, 1], p[:, 0]), np.where(axis == 2, p[:, 1], p[:, 2])], -1)
    key = scene.texture_key[oid] * 13 + 64 * part + facet
    tex = fbm(table, uv_face, key, (0.04, 0.12, 0.5))[:, None]
    paint = scene.colour_rgb[oid].astype(np.float32)
    if shapes.style == "box":
        # the box world: matte, strongly textured faces (the dense alignment's exact model)
        return np.clip(paint * (0.5 + tex) + 0.25 * (tex - 0.5), 0, 1), np.zeros(om.size, dtype=np.float32)
    # paint is smooth: a faint texture (dirt, panel lines) rather than a pattern
    albedo = np.clip(paint * (0.8 + 0.4 * tex) + 0.10 * (tex - 0.5), 0, 1)
    reflect = np.full(om.size, 0.07, dtype=np.float32)
    trim = (part == PART_HULL) & np.isin(facet, TRIM_FACETS)
    albedo = np.where(trim[:, None], 0.07 + 0.10 * tex, albedo)
    reflect[trim] = 0.03
    glass = (part == PART_CABIN) & (facet != CABIN_ROOF)
    albedo = np.where(glass[:, None], 0.05 + 0.08 * tex + 0.05 * paint, albedo)
    reflect[glass] = 0.16
    r = shapes.wheel_r[oid]
    axle_x = np.where(p[:, 0] > 0, shapes.wheel_x[oid, 0], shapes.wheel_x[oid, 2])
    rim = (part == PART_WHEEL) & (facet == 1) & (np.hypot(p[:, 0] - axle_x, p[:, 1] + r) < 0.62 * r)
    tyre = (part == PART_WHEEL) & ~rim
    albedo = np.where(tyre[:, None], 0.05 + 0.07 * tex, albedo)
    albedo = np.where(rim[:, None], 0.45 + 0.3 * tex, albedo)
    reflect[tyre] = 0.02
    reflect[rim] = 0.10
    arch = part == PART_ARCH
    albedo = np.where(arch[:, None], 0.03 + 0.05 * tex, albedo)
    reflect[arch] = 0.0
    return albedo.astype(np.float32), reflect


def shade(scene: Scene, hits: RayHits, table: np.ndarray, camera: np.ndarray, shapes: BodyShapes) -> np.ndarray:
    """(M, 3) float32 linear RGB in [0, 1] of the hit points (``table``: :func:`geometry.synth.textures.lattice_table`).

    Objects get Lambert shading from their per-pixel normal plus a specular part that depends on the
    camera (``camera``: its centre in rect): a reflection of the surroundings weighted by Schlick's
    Fresnel term, and the sun's highlight. The two views therefore differ on cars, as real ones do.
    """
    m = hits.depth_m.size
    rgb = np.zeros((m, 3), dtype=np.float32)
    xyz = hits.xyz_in_rect
    g = np.flatnonzero(hits.object_id == GROUND_ID)
    ground_xz = np.stack([xyz[g, 0], xyz[g, 2]], -1)
    rgb[g] = ground_albedo(table, ground_xz, scene.ground_key) * (0.95 * _ground_shadow(scene, ground_xz))[:, None]
    wl = np.flatnonzero(hits.object_id == WALL_ID)
    rgb[wl] = wall_albedo(table, np.stack([xyz[wl, 0], xyz[wl, 1]], -1), scene.wall_key) * 0.85
    om = np.flatnonzero(hits.object_id >= 0)
    if om.size:
        albedo, f0 = _object_albedo(scene, hits, om, table, shapes)
        n = hits.normal[om]
        diffuse = _AMBIENT + (1.0 - _AMBIENT) * np.clip(n @ _LIGHT_DIR, 0.0, None)
        view = camera[None, :] - xyz[om]
        view /= np.linalg.norm(view, axis=1, keepdims=True)
        cos_v = np.clip(np.einsum("ij,ij->i", n, view), 0.0, 1.0)
        refl = 2.0 * cos_v[:, None] * n - view
        fresnel = f0 + (1.0 - f0) * (1.0 - cos_v) ** 5 * (f0 > 0)
        sun = np.clip(refl @ _LIGHT_DIR, 0.0, None) ** 48
        spec = fresnel * (environment_radiance(table, refl, scene.wall_key) + 2.0 * sun)
        rgb[om] = np.clip(albedo * diffuse[:, None].astype(np.float32) + spec[:, None].astype(np.float32), 0, 1)
    return rgb


def to_uint8(rgb: np.ndarray, gain: float, sigma: float, rng: np.random.Generator) -> np.ndarray:
    img = rgb * (255.0 * gain)
    if sigma > 0:
        img = img + sigma * rng.standard_normal(img.shape, dtype=np.float32)
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)
