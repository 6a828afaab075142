"""Car and van bodies of the synthetic renderer, and the ray caster that hits them (numpy only).

A body is built in the object frame (origin at the bottom centre, x along the heading, y down,
z lateral) from primitives that a ray can be intersected with in closed form:

- the **hull** (lower body): a convex polyhedron. Its plan view is a polygon on a superellipse
  (rounded front, rear and corners), its front and rear are bevelled above and below a bumper band
  (sloped hood/trunk, receding lower bumper), its sides above and below a waist band, and it
  starts ``clearance`` above the road (the road is seen under the car);
- the **cabin**: a convex polyhedron with a sloped windshield and rear window, sides leaning in;
- four **wheel arches** cut out of the hull (finite cylinders along z; the hull minus the arches is
  what a ray hits), and four **wheels** (finite cylinders) inside them, standing on the road.

The union of the parts is exactly the label's box ``h w l``: the bumper bands reach ``x = +-l/2``,
the waist bands ``z = +-w/2``, the roof ``y = -h`` and the wheels touch ``y = 0`` (all by
construction; a test checks the extents on rendered points). The shape is a function of the
object's type and dimensions only, so labels describe the rendered geometry exactly.

Surfaces: ``part`` 0 hull, 1 cabin, 2 wheel, 3 arch (inside of a wheel arch); ``facet`` the
plane index of a polyhedron (see ``HULL_*``/``CABIN_*``), for wheels 0 tread, 1 outer cap, 2 inner
cap, for arches 0 the arch's curved surface, 1 its inner end.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

PART_HULL, PART_CABIN, PART_WHEEL, PART_ARCH = 0, 1, 2, 3

# Plan-view polygon: vertices per quadrant on |x/a|^m + |z/b|^n = 1 at these parameter angles
# (fractions of 90 degrees), denser towards the corner where the outline bends.
_BEV_ANGLES = np.array([0.0, 0.3, 0.55, 0.72, 0.86, 1.0])
_N_BEV = 4 * (len(_BEV_ANGLES) - 1)
# hull facet indices after the plan-view edges
HULL_TOP, HULL_BOTTOM = _N_BEV, _N_BEV + 1
HULL_FRONT_LOW, HULL_FRONT_HIGH, HULL_REAR_LOW, HULL_REAR_HIGH = range(_N_BEV + 2, _N_BEV + 6)
HULL_SIDE_LOW = (_N_BEV + 6, _N_BEV + 7)     # +z, -z
HULL_SIDE_HIGH = (_N_BEV + 8, _N_BEV + 9)
N_HULL = _N_BEV + 10
CABIN_ROOF, CABIN_BASE, CABIN_WINDSHIELD, CABIN_REAR = 0, 1, 2, 3
CABIN_SIDES = (4, 5)
N_CABIN = 6
# facets of black plastic trim (below the bumper and waist bands, the underbody)
TRIM_FACETS = (HULL_BOTTOM, HULL_FRONT_LOW, HULL_REAR_LOW) + HULL_SIDE_LOW


@dataclass(frozen=True)
class BodyShapes:
    """The bodies of N objects: planes ``n . p <= d`` as (N, K, 4) ``(nx, ny, nz, d)`` with unit
    normals, in the object frame; wheels and arches as (N, 4) axle positions and lateral extents."""

    location: np.ndarray   # (N, 3) bottom centre in rect
    cos: np.ndarray        # (N,) cos(ry)
    sin: np.ndarray        # (N,)
    hull: np.ndarray       # (N, N_HULL, 4)
    cabin: np.ndarray      # (N, N_CABIN, 4)
    wheel_x: np.ndarray    # (N, 4) axle x of each wheel (front left, front right, rear left, rear right)
    wheel_side: np.ndarray  # (N, 4) +1 / -1: the side (z sign) of each wheel
    wheel_r: np.ndarray    # (N,) radius; axles at y = -wheel_r
    wheel_z: np.ndarray    # (N, 2) |z| range of a wheel (inner, outer)
    arch_r: np.ndarray     # (N,)
    arch_z: np.ndarray     # (N, 2) |z| range of an arch cut (inner, beyond the side)
    dimensions: np.ndarray  # (N, 3) h w l
    style: str = "car"     # "car", or "box": the hull is the label box itself, nothing else


def _plane(n: np.ndarray, d: np.ndarray) -> np.ndarray:
    """(N, 3) normals (not unit) and (N,) offsets -> (N, 4) unit-normal planes."""
    norm = np.linalg.norm(n, axis=1, keepdims=True)
    return np.concatenate([n / norm, (d / norm[:, 0])[:, None]], axis=1)


def _bevel(axis: int, sign: float, extent: np.ndarray, y_band: np.ndarray, y_end: np.ndarray,
           inset: np.ndarray) -> np.ndarray:
    """The plane through the band edge ``(sign*extent, y_band)`` and ``(sign*(extent-inset), y_end)``
    along ``axis`` (0 x, 2 z), keeping the inside: ``sign*p_axis + k (y - y_band) <= extent``."""
    k = inset / (y_end - y_band)  # k > 0 below the band (y_end > y_band), k < 0 above it
    n = np.zeros((extent.size, 3))
    n[:, axis] = sign
    n[:, 1] = k
    return _plane(n, extent + k * y_band)


def _axis_box(lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """(N, 3) low and high corners of axis-aligned boxes (object frame) -> (N, 6, 4) planes."""
    eye = np.eye(3)
    n = lo.shape[0]
    return np.stack([_plane(np.tile(sign * eye[axis], (n, 1)), sign * (hi if sign > 0 else lo)[:, axis])
                     for axis in range(3) for sign in (1.0, -1.0)], axis=1)


def _box_shapes(types: np.ndarray, dimensions: np.ndarray, location: np.ndarray, ry: np.ndarray) -> BodyShapes:
    """Two boxes per object, whose union is exactly h w l. Car: body (lower 55 %, full size) and
    cabin (upper 45 %, 50 % long, 86 % wide, set back); Van: box (full height, rear 78 %) and hood
    (lower 50 %, front 22 %)."""
    h, w, l = (dimensions[:, k] for k in range(3))
    n = h.size
    van = np.asarray(types) == "Van"
    body_len, body_h = np.where(van, 0.78 * l, l), np.where(van, h, 0.55 * h)
    body_x = np.where(van, -0.11 * l, 0.0)
    top_len, top_h = np.where(van, 0.22 * l, 0.5 * l), np.where(van, 0.5 * h, 0.45 * h)
    top_w, top_x = np.where(van, w, 0.86 * w), np.where(van, 0.39 * l, -0.06 * l)
    top_bottom = np.where(van, 0.0, -0.55 * h)
    hull = _axis_box(np.stack([body_x - body_len / 2, -body_h, -w / 2], 1),
                     np.stack([body_x + body_len / 2, np.zeros(n), w / 2], 1))
    cabin = _axis_box(np.stack([top_x - top_len / 2, top_bottom - top_h, -top_w / 2], 1),
                      np.stack([top_x + top_len / 2, top_bottom, top_w / 2], 1))
    zeros = np.zeros((n, 4))
    return BodyShapes(location=location, cos=np.cos(ry), sin=np.sin(ry), hull=hull, cabin=cabin,
                      wheel_x=zeros, wheel_side=np.ones((n, 4)), wheel_r=np.zeros(n), wheel_z=zeros[:, :2],
                      arch_r=np.zeros(n), arch_z=zeros[:, :2], dimensions=dimensions, style="box")


def body_shapes(types: np.ndarray, dimensions: np.ndarray, location: np.ndarray,
                rotation_y: np.ndarray, style: str = "car") -> BodyShapes:
    """Build the bodies of N objects (``types`` "Car" or "Van", dimensions h w l, metres).

    ``style`` "box" makes every body two boxes (matte, strongly textured): for tests of geometry that
    assumes box-shaped objects."""
    dimensions = np.asarray(dimensions, dtype=np.float64).reshape(-1, 3)
    location = np.asarray(location, dtype=np.float64).reshape(-1, 3)
    ry = np.asarray(rotation_y, dtype=np.float64).reshape(-1)
    if style == "box":
        return _box_shapes(types, dimensions, location, ry)
    if style != "car":
        raise ValueError(f"unknown body style {style!r}")
    h, w, l = (dimensions[:, k] for k in range(3))
    n = h.size
    van = np.asarray(types) == "Van"
    a, b = l / 2, w / 2
    # plan view: rounder corners for cars than for vans
    mx = np.where(van, 3.0, 2.0)
    nz = np.where(van, 5.0, 2.6)
    th = _BEV_ANGLES * (np.pi / 2)
    qx = a[:, None] * np.cos(th)[None] ** (2.0 / mx[:, None])
    qz = b[:, None] * np.sin(th)[None] ** (2.0 / nz[:, None])
    qx[:, -1] = 0.0
    qz[:, 0] = 0.0
    # counter-clockwise in (x, z): quadrant (+,+), then (-,+), (-,-), (+,-)
    vx = np.concatenate([qx, -qx[:, ::-1][:, 1:], -qx[:, 1:], qx[:, ::-1][:, 1:-1]], axis=1)
    vz = np.concatenate([qz, qz[:, ::-1][:, 1:], -qz[:, 1:], -qz[:, ::-1][:, 1:-1]], axis=1)
    ex = np.roll(vx, -1, axis=1) - vx
    ez = np.roll(vz, -1, axis=1) - vz
    # the outward normal of a counter-clockwise edge (ex, ez) in the x-z plane is (ez, -ex)
    bev_n = np.stack([ez, np.zeros_like(ez), -ex], axis=-1)
    bev_d = bev_n[..., 0] * vx + bev_n[..., 2] * vz
    bev = np.concatenate([bev_n / np.linalg.norm(bev_n, axis=-1, keepdims=True),
                          (bev_d / np.linalg.norm(bev_n, axis=-1))[..., None]], axis=-1)
    if np.any(bev[..., 3] <= 0):  # the origin must be inside every edge: a convex outline
        raise ValueError("body outline is not convex around its centre")

    clearance = np.where(van, 0.11, 0.13) * h
    belt = np.where(van, 0.42, 0.52) * h          # hull top (hood, waist), from the road
    f_band = (np.where(van, 0.26, 0.30) * h, np.where(van, 0.36, 0.40) * h)   # front bumper band
    r_band = (np.where(van, 0.26, 0.32) * h, np.where(van, 0.40, 0.42) * h)   # rear bumper band
    s_band = (0.34 * h, 0.44 * h)                                               # waist band
    planes = [bev]
    for p in (_plane(np.tile([0.0, -1.0, 0.0], (n, 1)), belt),
              _plane(np.tile([0.0, 1.0, 0.0], (n, 1)), -clearance),
              _bevel(0, 1.0, a, -f_band[0], -clearance, np.where(van, 0.16, 0.28)),
              _bevel(0, 1.0, a, -f_band[1], -belt, np.where(van, 0.12, 0.30)),
              _bevel(0, -1.0, a, -r_band[0], -clearance, np.where(van, 0.14, 0.24)),
              _bevel(0, -1.0, a, -r_band[1], -belt, np.where(van, 0.06, 0.22)),
              _bevel(2, 1.0, b, -s_band[0], -clearance, np.full(n, 0.12)),
              _bevel(2, -1.0, b, -s_band[0], -clearance, np.full(n, 0.12)),
              _bevel(2, 1.0, b, -s_band[1], -belt, np.full(n, 0.06)),
              _bevel(2, -1.0, b, -s_band[1], -belt, np.full(n, 0.06))):
        planes.append(p[:, None, :])
    hull = np.concatenate(planes, axis=1)

    # cabin: base footprint x in [rear0, front0], roof x in [rear1, front1], half widths zb -> zr
    front0 = np.where(van, 0.30, 0.20) * l
    front1 = np.where(van, 0.16, 0.02) * l
    rear0 = np.where(van, -0.5 * l + 0.04, -0.30 * l)
    rear1 = np.where(van, -0.5 * l + 0.10, -0.20 * l)
    zb, zr = np.where(van, 0.45, 0.42) * w, np.where(van, 0.41, 0.35) * w
    rise = h - belt
    cabin = np.stack([
        _plane(np.tile([0.0, -1.0, 0.0], (n, 1)), h),                  # roof: y >= -h
        _plane(np.tile([0.0, 1.0, 0.0], (n, 1)), -belt + 0.01),       # base, just inside the hull
        _bevel(0, 1.0, front0, -belt, -h, front0 - front1),
        _bevel(0, -1.0, -rear0, -belt, -h, rear1 - rear0),
        _bevel(2, 1.0, zb, -belt, -h, zb - zr),
        _bevel(2, -1.0, zb, -belt, -h, zb - zr),
    ], axis=1)

    wheel_r = np.where(van, 0.16, 0.205) * h
    axle_f = a - np.where(van, 0.17, 0.20) * l
    axle_r = -a + np.where(van, 0.20, 0.21) * l
    wheel_x = np.stack([axle_f, axle_f, axle_r, axle_r], axis=1)
    wheel_side = np.tile([1.0, -1.0, 1.0, -1.0], (n, 1))
    wheel_z = np.stack([b - 0.02 * w - 0.13 * w, b - 0.02 * w], axis=1)
    arch_r = wheel_r + 0.05 * h
    arch_z = np.stack([b - 0.25 * w, b + 0.05], axis=1)
    return BodyShapes(location=location, cos=np.cos(ry), sin=np.sin(ry), hull=hull, cabin=cabin, wheel_x=wheel_x,
                      wheel_side=wheel_side, wheel_r=wheel_r, wheel_z=wheel_z, arch_r=arch_r, arch_z=arch_z,
                      dimensions=dimensions)


@dataclass
class BodyHits:
    """First surface of one body hit by P rays (object frame): t (P,) ray parameter (inf: missed),
    part (P,) int64 (-1: missed), facet (P,) int64, normal (P, 3) unit outward normal."""

    t: np.ndarray
    part: np.ndarray
    facet: np.ndarray
    normal: np.ndarray


_EPS = 1e-6


def _polyhedron(o: np.ndarray, d: np.ndarray, planes: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Ray interval in a convex polyhedron: o (3,), d (P, 3), planes (K, 4) -> entry (P,), exit (P,),
    entry facet (P,) (entry > exit: missed).

    The (P, K) search for the entry and exit planes runs in float32 (it is the renderer's hot loop);
    the two chosen planes are then intersected again in float64, so the hit points are exact.
    """
    normals = planes[:, :3]
    num = planes[:, 3] - normals @ o           # (K,) > 0 where the origin is inside the plane
    den = d.astype(np.float32) @ normals.T.astype(np.float32)  # (P, K)
    with np.errstate(divide="ignore", invalid="ignore"):
        t = num.astype(np.float32) / den
    entering = den < 0
    enter = np.where(entering, t, np.float32(-np.inf))
    facet = enter.argmax(axis=1)
    t[entering] = np.inf
    leave = t.argmin(axis=1)
    # den = +0 (parallel) falls on the leaving side with t = +-inf: inside forever or never, as it must
    den_in = np.einsum("pk,pk->p", d, normals[facet])
    den_out = np.einsum("pk,pk->p", d, normals[leave])
    with np.errstate(divide="ignore", invalid="ignore"):
        t0 = np.where(den_in < 0, num[facet] / den_in, np.inf)
        t1 = np.where(den_out > 0, num[leave] / den_out, np.where(num[leave] >= 0, np.inf, -np.inf))
    return t0, t1, facet


def _box_interval(o: np.ndarray, d: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Slab test against the axis-aligned box [lo, hi] (object frame): entry, exit (P,)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        t0 = np.full(d.shape[0], -np.inf)
        t1 = np.full(d.shape[0], np.inf)
        for k in range(3):
            inv = 1.0 / d[:, k]
            ta, tb = (lo[k] - o[k]) * inv, (hi[k] - o[k]) * inv
            t0 = np.fmax(t0, np.minimum(ta, tb))
            t1 = np.fmin(t1, np.maximum(ta, tb))
    return t0, t1


def _cylinder(o: np.ndarray, d: np.ndarray, cx: float, cy: float, r: float, z0: float, z1: float
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Ray interval in the cylinder (x-cx)^2 + (y-cy)^2 <= r^2, z0 <= z <= z1: entry, exit (P,) and
    whether each is on a cap (P,) bool (entry > exit: missed)."""
    dx, dy, dz = d[:, 0], d[:, 1], d[:, 2]
    X, Y = o[0] - cx, o[1] - cy
    A = dx * dx + dy * dy
    B = 2.0 * (X * dx + Y * dy)
    C = X * X + Y * Y - r * r
    disc = B * B - 4.0 * A * C
    with np.errstate(divide="ignore", invalid="ignore"):
        sq = np.sqrt(np.maximum(disc, 0.0))
        c0 = (-B - sq) / (2.0 * A)
        c1 = (-B + sq) / (2.0 * A)
        ta, tb = (z0 - o[2]) / dz, (z1 - o[2]) / dz
    axial = A < 1e-18  # along the axis: inside the circle for all t or never
    c0 = np.where(disc < 0, np.inf, np.where(axial, np.where(C < 0, -np.inf, np.inf), c0))
    c1 = np.where(disc < 0, -np.inf, np.where(axial, np.where(C < 0, np.inf, -np.inf), c1))
    flat = dz == 0
    inside_z = (z0 <= o[2]) & (o[2] <= z1)
    s0 = np.where(flat, -np.inf if inside_z else np.inf, np.minimum(ta, tb))
    s1 = np.where(flat, np.inf if inside_z else -np.inf, np.maximum(ta, tb))
    return np.maximum(c0, s0), np.minimum(c1, s1), s0 > c0, s1 < c1


def intersect_body(shapes: BodyShapes, j: int, o: np.ndarray, d: np.ndarray) -> BodyHits:
    """First hit of P rays ``o + t d`` (object frame of object ``j``: o (3,), d (P, 3)) on its body."""
    p = d.shape[0]
    out = BodyHits(t=np.full(p, np.inf), part=np.full(p, -1, dtype=np.int64), facet=np.zeros(p, dtype=np.int64),
                   normal=np.zeros((p, 3)))
    h, w, l = shapes.dimensions[j]
    # only rays through the object's box can hit it; of those only rays through its lower part
    # (below the arches' tops) can hit a wheel or an arch
    b0, b1 = _box_interval(o, d, np.array([-l / 2, -h, -w / 2]), np.array([l / 2, 0.0, w / 2]))
    sel = np.flatnonzero((b0 <= b1) & (b1 > _EPS))
    if sel.size == 0:
        return out
    ds = d[sel]
    if shapes.style == "box":
        for prt, planes in ((PART_HULL, shapes.hull[j]), (PART_CABIN, shapes.cabin[j])):
            t0, t1, facet = _polyhedron(o, ds, planes)
            hit = (t0 <= t1) & (t0 > _EPS) & (t0 < out.t[sel])
            out.t[sel[hit]], out.part[sel[hit]], out.facet[sel[hit]] = t0[hit], prt, facet[hit]
            out.normal[sel[hit]] = planes[facet[hit], :3]
        return out
    low0, low1 = _box_interval(o, ds, np.array([-l / 2, -2.0 * shapes.arch_r[j], -w / 2]),
                               np.array([l / 2, 0.0, w / 2]))
    low = np.flatnonzero((low0 <= low1) & (low1 > _EPS))
    hits = _intersect_selected(shapes, j, o, ds, low)
    out.t[sel], out.part[sel], out.facet[sel], out.normal[sel] = hits.t, hits.part, hits.facet, hits.normal
    return out


def _intersect_selected(shapes: BodyShapes, j: int, o: np.ndarray, d: np.ndarray, low: np.ndarray) -> BodyHits:
    """:func:`intersect_body` for rays through the box; ``low``: those also through its lower part."""
    p = d.shape[0]
    best_t = np.full(p, np.inf)
    part = np.full(p, -1, dtype=np.int64)
    facet = np.zeros(p, dtype=np.int64)
    normal = np.zeros((p, 3))

    def take(idx: np.ndarray, t: np.ndarray, prt: int, fct, nrm) -> None:
        win = t < best_t[idx]
        wi = idx[win]
        best_t[wi] = t[win]
        part[wi] = prt
        facet[wi] = fct[win] if np.ndim(fct) else fct
        normal[wi] = nrm(win)

    # hull minus the arches: the hull's entry unless it lies inside an arch, else that arch's exit
    a0, a1, hf = _polyhedron(o, d, shapes.hull[j])
    hull_ok = (a0 <= a1) & (a0 > _EPS)
    r, ra = shapes.wheel_r[j], shapes.arch_r[j]
    hull_t = np.where(hull_ok, a0, np.inf)
    dl = d[low]
    sign_dz = np.sign(dl[:, 2])
    arch_t = np.full(low.size, np.inf)
    arch_cap = np.zeros(low.size, dtype=bool)
    arch_cx = np.zeros(low.size)
    a0l, a1l, okl = a0[low], a1[low], hull_ok[low]
    for k in range(4):
        side = shapes.wheel_side[j, k]
        zi, zo = shapes.arch_z[j]
        z0, z1 = (zi, zo) if side > 0 else (-zo, -zi)
        e, x, _, x_cap = _cylinder(o, dl, shapes.wheel_x[j, k], -r, ra, z0, z1)
        inside = okl & (e <= x) & (e < a0l) & (a0l < x)
        hull_t[low[inside]] = np.inf
        cut = inside & (x <= a1l)
        arch_t[cut] = x[cut]
        arch_cap[cut] = x_cap[cut]
        arch_cx[cut] = shapes.wheel_x[j, k]
    every = np.arange(p)
    take(every, hull_t, PART_HULL, hf, lambda win: shapes.hull[j][hf[win], :3])

    def arch_normal(win: np.ndarray) -> np.ndarray:
        # the hull's surface inside the arch faces the axle (or, at the arch's inner end, outwards)
        t, dw = arch_t[win], dl[win]
        px, py = o[0] + t * dw[:, 0] - arch_cx[win], o[1] + t * dw[:, 1] + r
        radial = -np.stack([px, py, np.zeros_like(px)], -1) / ra
        cap = np.stack([np.zeros_like(px), np.zeros_like(px), -sign_dz[win]], -1)
        return np.where(arch_cap[win][:, None], cap, radial)

    take(low, arch_t, PART_ARCH, arch_cap.astype(np.int64), arch_normal)
    c0, c1, cf = _polyhedron(o, d, shapes.cabin[j])
    take(every, np.where((c0 <= c1) & (c0 > _EPS), c0, np.inf), PART_CABIN, cf,
         lambda win: shapes.cabin[j][cf[win], :3])
    for k in range(4):
        side = shapes.wheel_side[j, k]
        zi, zo = shapes.wheel_z[j]
        z0, z1 = (zi, zo) if side > 0 else (-zo, -zi)
        cx = shapes.wheel_x[j, k]
        e, x, e_cap, _ = _cylinder(o, dl, cx, -r, r, z0, z1)
        t = np.where((e <= x) & (e > _EPS), e, np.inf)
        # cap seen: outer (1) when its normal -sign(dz) points to the wheel's side, else inner (2)
        f = np.where(e_cap, np.where(-sign_dz == side, 1, 2), 0)

        def wheel_normal(win: np.ndarray, t=t, cx=cx, e_cap=e_cap) -> np.ndarray:
            tw, dw = t[win], dl[win]
            px, py = o[0] + tw * dw[:, 0] - cx, o[1] + tw * dw[:, 1] + r
            radial = np.stack([px / r, py / r, np.zeros_like(px)], -1)
            cap = np.stack([np.zeros_like(px), np.zeros_like(px), -sign_dz[win]], -1)
            return np.where(e_cap[win][:, None], cap, radial)

        take(low, t, PART_WHEEL, f, wheel_normal)
    return BodyHits(t=best_t, part=part, facet=facet, normal=normal)
