"""Ray casting of the synthetic world: the first surface each camera ray hits (vectorised numpy).

Each camera casts its rays from its true centre ``C = -M^-1 p4`` (``P = [M | p4]``), so the left and
right images are exactly the projections of one 3D scene through KITTI's full P2 and P3. The
background is the ground plane at the camera height and a far wall; objects are the car bodies of
:mod:`geometry.synth.shapes`, tested only against the rays of the pixels inside their projected box.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from geometry.boxes3d import corners_from_boxes
from geometry.shapes import check_shape
from geometry.synth.scenes import Scene
from geometry.synth.settings import SynthSettings
from geometry.synth.shapes import BodyShapes, body_shapes, intersect_body

# Object ids in the per-pixel buffers for what is not an object.
GROUND_ID = -1
WALL_ID = -2


def camera_centre(P: np.ndarray) -> np.ndarray:
    """(3, 4) projection matrix -> (3,) camera centre in rect: ``C = -M^-1 p4``."""
    return -np.linalg.solve(P[:, :3], P[:, 3])


def ray_directions(P: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """(M, 2) pixels -> (M, 3) directions ``M^-1 (u, v, 1)`` (z component 1: ``t`` is depth)."""
    uv1 = np.concatenate([uv, np.ones((uv.shape[0], 1))], axis=1)
    return uv1 @ np.linalg.inv(P[:, :3]).T


def backproject(P: np.ndarray, uv: np.ndarray, depth_m: np.ndarray) -> np.ndarray:
    """(M, 2) pixels of camera P and (M,) depths along its optical axis -> (M, 3) points in rect."""
    uv = np.asarray(uv, dtype=np.float64)
    check_shape(uv, ("M", 2), "uv")
    return camera_centre(P) + np.asarray(depth_m, dtype=np.float64)[:, None] * ray_directions(P, uv)


@dataclass
class RayHits:
    """What each of M rays hits first (float64).

    depth_m: (M,) distance along the camera's optical axis; object_id: (M,) int64, object index,
    ``GROUND_ID`` or ``WALL_ID``; part: (M,) the body part hit (``geometry.synth.shapes.PART_*``: 0 hull,
    1 cabin, 2 wheel, 3 wheel arch), -1 for ground and wall; face: (M,) the facet of that part
    (``geometry.synth.shapes``), -1 for ground and wall; xyz_in_rect: (M, 3); surface_xyz: (M, 3) hit point in
    the object frame (origin at the bottom centre, x heading, y down) for objects, in rect for ground
    and wall; normal: (M, 3) unit surface normal in rect, facing the ray's side.
    """

    depth_m: np.ndarray
    object_id: np.ndarray
    face: np.ndarray
    xyz_in_rect: np.ndarray
    surface_xyz: np.ndarray
    part: np.ndarray
    normal: np.ndarray
    pair_ray: np.ndarray = field(repr=False)     # (K,) rays of all (ray, object) hits, any depth
    pair_object: np.ndarray = field(repr=False)  # (K,)


def cast_rays(origin: np.ndarray, dirs: tuple[np.ndarray, np.ndarray, np.ndarray], pair_ray: np.ndarray,
              pair_obj: np.ndarray, shapes: BodyShapes, settings: SynthSettings) -> RayHits:
    """Cast M rays ``origin + t (dx, dy, dz)`` against ground, wall and the (ray, object) candidate pairs.

    ``dirs``: three (M,) float64 arrays, the direction components in rect (per component rather than
    (M, 3), which keeps every step a flat vector operation).
    """
    dx, dy, dz = dirs
    m = dx.size
    # background: ground plane y = camera height (rays going down), else the wall z = wall_distance
    with np.errstate(divide="ignore", invalid="ignore"):
        t_ground = np.where(dy > 1e-9, (settings.camera_height_m - origin[1]) / dy, np.inf)
    t_wall = (settings.wall_distance_m - origin[2]) / dz
    is_ground = t_ground < t_wall
    depth = np.where(is_ground, t_ground, t_wall)
    object_id = np.where(is_ground, GROUND_ID, WALL_ID).astype(np.int64)
    face = np.full(m, -1, dtype=np.int64)
    part = np.full(m, -1, dtype=np.int64)
    normal = np.zeros((m, 3))
    normal[:, 1] = np.where(is_ground, -1.0, 0.0)
    normal[:, 2] = np.where(is_ground, 0.0, -1.0)

    # each object's body in its own frame (rotation about y only: local = R^T (p - location)); the
    # pairs are grouped by object so that each group is one batch against one plane set
    order = np.argsort(pair_obj, kind="stable")
    pair_ray, pair_obj = pair_ray[order], pair_obj[order]
    k = pair_ray.size
    pair_t = np.full(k, np.inf)
    pair_part = np.full(k, -1, dtype=np.int64)
    pair_facet = np.zeros(k, dtype=np.int64)
    pair_local = np.zeros((k, 3))
    pair_normal = np.zeros((k, 3))
    bounds = np.searchsorted(pair_obj, np.arange(shapes.cos.size + 1))
    for j in np.flatnonzero(np.diff(bounds)):  # one batch per object: its own plane set
        sl = slice(bounds[j], bounds[j + 1])
        r = pair_ray[sl]
        c, s = shapes.cos[j], shapes.sin[j]
        rel = origin - shapes.location[j]
        o_loc = np.array([c * rel[0] - s * rel[2], rel[1], s * rel[0] + c * rel[2]])
        d_loc = np.stack([c * dx[r] - s * dz[r], dy[r], s * dx[r] + c * dz[r]], -1)
        hits = intersect_body(shapes, int(j), o_loc, d_loc)
        pair_t[sl] = hits.t
        pair_part[sl] = hits.part
        pair_facet[sl] = hits.facet
        pair_normal[sl] = hits.normal
        with np.errstate(invalid="ignore"):
            pair_local[sl] = o_loc + np.where(np.isfinite(hits.t), hits.t, 0.0)[:, None] * d_loc
    hit_idx = np.flatnonzero(np.isfinite(pair_t))
    hr = pair_ray[hit_idx]
    pair_object = pair_obj[hit_idx]
    surface_local = np.zeros((m, 3))
    if hit_idx.size:
        order = np.lexsort((pair_t[hit_idx], hr))
        sorted_ray = hr[order]
        first = np.ones(order.size, dtype=bool)
        first[1:] = sorted_ray[1:] != sorted_ray[:-1]
        win = hit_idx[order[first]]          # nearest pair per ray
        win_ray = pair_ray[win]
        closer = pair_t[win] < depth[win_ray]
        win, win_ray = win[closer], win_ray[closer]
        depth[win_ray] = pair_t[win]
        oid = pair_obj[win]
        object_id[win_ray] = oid
        part[win_ray] = pair_part[win]
        face[win_ray] = pair_facet[win]
        surface_local[win_ray] = pair_local[win]
        normal[win_ray] = _rotate(pair_normal[win], shapes.cos[oid], shapes.sin[oid])
    xyz = np.stack([origin[0] + depth * dx, origin[1] + depth * dy, origin[2] + depth * dz], -1)
    surface = np.where((object_id >= 0)[:, None], surface_local, xyz)
    return RayHits(depth_m=depth, object_id=object_id, face=face, xyz_in_rect=xyz, surface_xyz=surface,
                   part=part, normal=normal, pair_ray=hr, pair_object=pair_object)


def scene_bodies(scene: Scene, body: str = "car") -> BodyShapes:
    """The bodies of the scene's objects (``body``: "car" or "box", see :class:`SynthSettings`)."""
    return body_shapes(scene.types, scene.dimensions, scene.location, scene.rotation_y, body)


def ray_components(dirs: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(M, 3) directions -> the three contiguous (M,) components :func:`cast_rays` takes."""
    return (np.ascontiguousarray(dirs[:, 0]), np.ascontiguousarray(dirs[:, 1]), np.ascontiguousarray(dirs[:, 2]))


def grid_directions(P: np.ndarray, width: int, height: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Directions ``M^-1 (u, v, 1)`` of every pixel centre, row-major, as three (H*W,) arrays."""
    m_inv = np.linalg.inv(P[:, :3])
    u = np.arange(width, dtype=np.float64)[None, :]
    v = np.arange(height, dtype=np.float64)[:, None]
    return tuple((m_inv[k, 0] * u + m_inv[k, 1] * v + m_inv[k, 2]).ravel() for k in range(3))


def _rotate(v: np.ndarray, c: np.ndarray, s: np.ndarray) -> np.ndarray:
    """Object frame -> rect rotation of (M, 3) vectors."""
    return np.stack([c * v[:, 0] + s * v[:, 2], v[:, 1], -s * v[:, 0] + c * v[:, 2]], -1)


def trace_rays(scene: Scene, settings: SynthSettings, P: np.ndarray, uv: np.ndarray) -> RayHits:
    """Cast rays of camera ``P`` ((3, 4), e.g. ``settings.P3``) through (M, 2) sub-pixel points.

    Tests every ray against every object (fine for a few thousand rays); the renderer itself only
    tests the pixels inside each object's projected 3D box.
    """
    uv = np.asarray(uv, dtype=np.float64)
    check_shape(uv, ("M", 2), "uv")
    n = scene.num_objects
    pair_ray = np.repeat(np.arange(uv.shape[0]), n)
    pair_obj = np.tile(np.arange(n), uv.shape[0])
    return cast_rays(camera_centre(P), ray_components(ray_directions(P, uv)), pair_ray, pair_obj,
                     scene_bodies(scene, settings.body), settings)


def object_corners(scene: Scene) -> np.ndarray:
    """(N, 8, 3) corners of the objects' 3D boxes (every body lies inside its box)."""
    return corners_from_boxes(scene.location, scene.dimensions, scene.rotation_y)


def project_rects(P: np.ndarray, corners: np.ndarray, width: int, height: int) -> np.ndarray:
    """(B, 8, 3) corners -> (B, 4) int64 pixel rectangles u0 v0 u1 v1 (inclusive, clipped; empty if u1 < u0)."""
    uvw = corners @ P[:, :3].T + P[:, 3]
    depth_ok = np.all(uvw[..., 2] > 1e-3, axis=1)
    uv = uvw[..., :2] / np.where(uvw[..., 2:3] > 1e-3, uvw[..., 2:3], 1.0)
    lo = np.floor(uv.min(axis=1))
    hi = np.ceil(uv.max(axis=1))
    # a box reaching behind the camera may cover any pixel
    lo = np.where(depth_ok[:, None], lo, 0)
    hi = np.where(depth_ok[:, None], hi, [width - 1, height - 1])
    lo = np.maximum(lo, 0)
    hi = np.minimum(hi, [width - 1, height - 1])
    return np.concatenate([lo, hi], axis=1).astype(np.int64)


def rect_pairs(rects: np.ndarray, width: int) -> tuple[np.ndarray, np.ndarray]:
    """(N, 4) inclusive pixel rectangles -> (K,) flat pixel index and (K,) object index of every pixel in each."""
    w = np.maximum(rects[:, 2] - rects[:, 0] + 1, 0)
    h = np.maximum(rects[:, 3] - rects[:, 1] + 1, 0)
    n = w * h
    box = np.repeat(np.arange(rects.shape[0]), n)
    start = np.cumsum(n) - n
    k = np.arange(n.sum()) - start[box]
    u = rects[box, 0] + k % np.maximum(w[box], 1)
    v = rects[box, 1] + k // np.maximum(w[box], 1)
    return v * width + u, box
