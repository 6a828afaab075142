"""The geometry's fast paths (docs/GEOMETRY.md section 5) compute what the plain code computed.

* the whole pipeline (``estimate_objects``: estimator, alignment, front surface, rectify) on
  rendered synthetic frames against the outputs of the implementation before the speed work
  (commit 8102355), stored in ``data/fast_paths_reference.npz``;
* the pieces, each against its plain formulation: the keypoint conflict check solved in one
  batch against the separate solves it replaced, one object at a time against the batch, the
  compiled SSD, NCC, ray-box and left-patch kernels against the array formulations they replaced,
  the packed pixels, the warp against float64 projection.

The reference file holds the old implementation's inputs (the oracle measurements of that time)
and outputs, and the rendered frames' checksums, so a changed renderer is told apart from a changed
geometry.
"""

from __future__ import annotations

import hashlib

import cv2
import numpy as np

from geometry.pipeline.alignment import AlignmentOptions
from geometry.calib import KITTI_P2, KITTI_P3, RectifiedStereo
from geometry.pipeline.dimension_fit import DimensionFitOptions
from geometry.pipeline.cameras import camera_offsets
from geometry.pipeline.estimator import EstimatorOptions, estimate_boxes
from geometry.detections import OUTPUT_NAMES, Detections
from geometry.pipeline.objects3d import estimate_objects
from geometry.pipeline.surface_alignment import FrontSurfaceOptions
from tests.support import TEST_DATA

REFERENCE = TEST_DATA / "geometry" / "fast_paths_reference.npz"
SPEED_WORK_OPTIONS = AlignmentOptions(max_pixels=600, front=FrontSurfaceOptions(
    max_pixels=300, min_pixels=5, quantile_near=0.10, quantile_far=0.25, residual_recess_m=0.0, candidates=13))
SEED, FRAMES = 41, 8


def _frames():
    from geometry.synth.render import render_frame
    from geometry.synth.settings import SynthSettings

    settings = SynthSettings()
    for i in range(FRAMES):
        yield render_frame(np.random.default_rng([SEED, i]), settings)


def _stored_measurements(ref, i: int) -> tuple[Detections, np.ndarray]:
    """Frame ``i``'s oracle measurements (0.5 px noise) and alignment start (3 m off, as
    bench_geometry.py), stored with the reference: the pipeline is compared on the very inputs the
    old implementation saw, whatever the oracle's keypoint rule is today."""
    rows = ref["input_frame"] == i
    dets = Detections(**{name: ref[f"input_{name}"][rows] for name in OUTPUT_NAMES})
    return dets, ref["z_start"][rows]


def _run(frame, dets: Detections, z_start: np.ndarray):
    # stages 1-4 only, with the settings of that time: the width/length refit (stage 3b) and the
    # denser pixel grids came after the speed work
    return estimate_objects(dets, frame.stereo, frame.left, frame.right, z_start_m=z_start,
                            alignment_options=SPEED_WORK_OPTIONS,
                            dimension_fit=DimensionFitOptions(enabled=False))


def _checksum(frame) -> str:
    return hashlib.sha256(frame.left.tobytes() + frame.right.tobytes()).hexdigest()[:16]


def test_pipeline_matches_the_implementation_before_the_speed_work() -> None:
    ref = np.load(REFERENCE)
    loc, ry, status, align_status = [], [], [], []
    for i, frame in enumerate(_frames()):
        assert _checksum(frame) == ref["checksums"][i], \
            "the synthetic renderer changed: the reference frames are gone (rewrite it with the old tree)"
        objs = _run(frame, *_stored_measurements(ref, i))
        loc.append(objs.location)
        ry.append(objs.rotation_y)
        status.append(objs.status)
        align_status.append(objs.align_status)
    loc, ry = np.concatenate(loc), np.concatenate(ry)
    assert len(loc) == len(ref["location"]) >= 20
    np.testing.assert_array_equal(np.concatenate(status), ref["status"])
    np.testing.assert_array_equal(np.concatenate(align_status), ref["align_status"])
    assert (ref["align_status"] == "aligned").sum() >= 20  # the alignment and the refinement ran
    ok = np.isfinite(ref["location"][:, 2])
    dz = np.abs(loc[ok, 2] - ref["location"][ok, 2])
    # measured: all within 2 mm (the warp's float32 rounding moves remap's 1/32 px bins)
    assert np.quantile(dz, 0.95) < 0.005 and dz.max() < 0.01, np.sort(dz)[-5:]
    assert np.abs(loc[ok] - ref["location"][ok]).max() < 0.01
    assert np.abs(ry[ok] - ref["rotation_y"][ok]).max() < 1e-3


W, H = 1242, 375
STEREO = RectifiedStereo(KITTI_P2, KITTI_P3)


def _measurements(rng: np.random.Generator, n: int):
    """Noisy boxes of random cars, with keypoints (some wrong: the conflict check must fire) and
    without (the tie retries must run)."""
    from geometry.boxes3d import alpha_from_ry, corners_from_boxes

    z = rng.uniform(5, 45, n)
    loc = np.stack([rng.uniform(-0.4, 0.4, n) * z, rng.uniform(1.5, 1.8, n), z], 1)
    hwl = np.stack([rng.uniform(1.4, 1.7, n), rng.uniform(1.5, 1.9, n), rng.uniform(3.5, 4.6, n)], 1)
    ry = rng.uniform(-np.pi, np.pi, n)
    c = corners_from_boxes(loc, hwl, ry)
    hi = np.array([W - 1, H - 1] * 2, dtype=float)
    uvl, uvr = STEREO.project_left(c), STEREO.project_right(c)
    bl = np.clip(np.concatenate([uvl.min(1), uvl.max(1)], 1) + rng.normal(0, 0.7, (n, 4)), 0, hi)
    br = np.clip(np.concatenate([uvr.min(1), uvr.max(1)], 1) + rng.normal(0, 0.7, (n, 4)), 0, hi)
    kc = rng.integers(-1, 4, n)
    ku = np.where(kc >= 0, rng.uniform(bl[:, 0], bl[:, 2]), np.nan)
    alpha = alpha_from_ry(ry, loc[:, 0], loc[:, 2]) + rng.normal(0, 0.05, n)
    return bl, br, ku, kc, hwl, alpha


def test_conflict_check_in_one_batch_equals_the_separate_solves() -> None:
    bl, br, ku, kc, hwl, alpha = _measurements(np.random.default_rng(3), 60)
    est = estimate_boxes(bl, br, ku, kc, hwl, alpha, STEREO, (W, H))
    # what the check did before: the keypoint solve and the keypoint-free solve as separate calls
    with_kp = estimate_boxes(bl, br, ku, kc, hwl, alpha, STEREO, (W, H),
                             options=EstimatorOptions(keypoint_conflict_px=np.inf))
    free = estimate_boxes(bl, br, ku, np.full(len(kc), -1), hwl, alpha, STEREO, (W, H))
    worse = (with_kp.has_keypoint & (free.status == "ok")
             & ~(with_kp.box_rms_px <= free.box_rms_px + EstimatorOptions().keypoint_conflict_px))
    assert 0 < worse.sum() < with_kp.has_keypoint.sum()
    np.testing.assert_array_equal(est.keypoint_conflict, worse)
    expect = np.where(worse[:, None], free.location, with_kp.location)
    np.testing.assert_array_equal(est.location, expect)
    np.testing.assert_array_equal(est.status, np.where(worse, free.status, with_kp.status))


def test_one_object_at_a_time_equals_the_batch() -> None:
    """Rows are independent: the batch (with the conflict solves and the tie retries folded in)
    gives each object what it gets alone, the rectify form (fixed depth, given state) too."""
    bl, br, ku, kc, hwl, alpha = _measurements(np.random.default_rng(4), 24)
    for kw in ({}, {"z_fixed": np.linspace(6, 40, 24)}):
        batch = estimate_boxes(bl, br, ku, kc, hwl, alpha, STEREO, (W, H), **kw)
        assert (batch.reason == "").sum() >= 5  # some solved with their keypoint
        for i in range(len(bl)):
            s = slice(i, i + 1)
            one = estimate_boxes(bl[s], br[s], ku[s], kc[s], hwl[s], alpha[s], STEREO, (W, H),
                                 **{k: v[s] for k, v in kw.items()})
            np.testing.assert_allclose(one.location, batch.location[s], rtol=0, atol=1e-9)
            assert one.status[0] == batch.status[i] and one.reason[0] == batch.reason[i]


def warp_to_right(uv, dz, mask, z, stereo):
    """The (N, K, P) right-image positions of the pixels at every candidate, as arrays (the numpy
    formulation of the kernels' warp)."""
    from geometry.pipeline.warp import warp_coefficients

    a_u, b_u, a_v, b_v, dz32 = (c[:, None, :] for c in warp_coefficients(uv, dz, mask, stereo))
    inv = np.float32(1.0) / (np.asarray(z, np.float32)[:, :, None] + dz32)
    return a_u + b_u * inv, a_v + b_v * inv


def _warp_scene(rng, n=3, p=120, k=7):
    """Pixels of n objects at k candidate depths whose warps cover the right image's borders."""
    uv = np.stack([rng.integers(0, W, (n, p)), rng.integers(150, H - 3, (n, p))], -1).astype(np.float64)
    dz = rng.uniform(-1.0, 1.0, (n, p))
    mask = rng.random((n, p)) > 0.2
    z = rng.uniform(4, 40, (n, k))
    return uv, dz, mask, z


def test_ssd_kernel_equals_the_sampled_arrays() -> None:
    from geometry.pipeline.alignment import bilinear_sample, photometric_cost, row_image

    rng = np.random.default_rng(7)
    right = cv2.GaussianBlur((rng.random((H, W, 3)) * 255).astype(np.uint8), (0, 0), 1.5)
    img = row_image(right, (140, H))
    uv, dz, mask, z = _warp_scene(rng)
    left = (rng.random(uv.shape[:2] + (3,)) * 255).astype(np.float32)
    cost, count = photometric_cost(None, img, uv, dz, mask, z, STEREO, left_values=left)
    # the plain formulation: the (N, K, P) warps sampled by OpenCV, the SSD averaged over the inside
    u_r, v_r = warp_to_right(uv, dz, mask, z, STEREO)
    samples, inside = bilinear_sample(img, u_r, v_r)
    valid = inside & mask[:, None, :]
    ssd = ((samples - left[:, None]) ** 2).sum(-1)
    plain = (ssd * valid).sum(-1) / np.maximum(valid.sum(-1), 1)
    assert valid.sum() < valid.size * 0.9 and (count == valid.sum(-1)).all()
    np.testing.assert_allclose(cost[np.isfinite(cost)], plain[np.isfinite(cost)], rtol=2e-4)


def test_ncc_kernel_equals_the_sampled_patches() -> None:
    from geometry.pipeline.surface_alignment import _cell_curves, _sample, _zero_mean, grey_of

    rng = np.random.default_rng(8)
    rgb = cv2.GaussianBlur((rng.random((H, W, 3)) * 255).astype(np.float32), (0, 0), 1.5)
    row0 = 130
    grey = grey_of(np.ascontiguousarray(rgb[row0:]))
    r, n_cells = 2, 4
    uv, dz, mask, z = _warp_scene(rng)
    lz, lnorm = _zero_mean((rng.random(uv.shape[:2] + (25,)) * 100).astype(np.float32))
    cell = rng.integers(0, n_cells, uv.shape[:2])
    curve, count = _cell_curves(grey, row0, r, uv, dz, mask, z, STEREO, lz, lnorm, cell, n_cells)
    # the plain formulation: each patch pixel sampled by OpenCV at its own offset position
    u_r, v_r = warp_to_right(uv, dz, mask, z, STEREO)
    du, dv = (g.ravel().astype(np.float32) for g in np.meshgrid(np.arange(-r, r + 1), np.arange(-r, r + 1)))
    patch = _sample(grey, row0, u_r[..., None] + du, v_r[..., None] + dv)        # (N, K, P, S)
    rz, rnorm = _zero_mean(patch)
    ncc = np.einsum("nkps,nps->nkp", rz, lz) / (rnorm * lnorm[:, None])
    inside = (u_r >= r) & (u_r <= grey.shape[1] - 1 - r)
    ncc = np.where(inside & np.isfinite(ncc), ncc, -1.0)
    onehot = (cell[..., None] == np.arange(n_cells)) & mask[..., None]
    plain = np.einsum("nkp,npc->nkc", ncc, onehot) / np.maximum(onehot.sum(1), 1)[:, None]
    assert (~inside & mask[:, None]).any() and (count == onehot.sum(1)).all()
    np.testing.assert_allclose(curve, plain, atol=2e-4)


def test_packed_pixels_keep_each_objects_pixels_in_order() -> None:
    from geometry.pipeline.warp import compact_pixels

    mask = np.array([[True, False, True, False], [False, False, False, True], [False] * 4])
    vals = np.arange(12).reshape(3, 4)
    pairs = np.stack([vals, -vals], -1)
    m, a, b = compact_pixels(mask, vals, pairs)
    assert m.shape == (3, 2)
    np.testing.assert_array_equal(m, [[True, True], [True, False], [False, False]])
    np.testing.assert_array_equal(a[m], vals[mask])
    np.testing.assert_array_equal(b[m], pairs[mask])


def test_warp_matches_the_float64_projection() -> None:

    rng = np.random.default_rng(6)
    uv = np.stack([rng.uniform(0, W, (4, 200)), rng.uniform(150, H, (4, 200))], -1)
    dz = rng.uniform(-1.5, 1.5, (4, 200))
    mask = rng.random((4, 200)) > 0.2
    z = rng.uniform(2, 80, (4, 30))
    u_r, v_r = warp_to_right(uv, dz, mask, z, STEREO)
    left, right = camera_offsets(STEREO)
    zp = z[:, :, None] + np.where(mask, dz, 0)[:, None, :]
    un, vn = ((uv[..., 0] - left.cx) / left.fx)[:, None], ((uv[..., 1] - left.cy) / left.fy)[:, None]
    zl, zr = zp + left.offset[2], zp + right.offset[2]
    u_true = (un * zl + right.offset[0] - left.offset[0]) / zr * right.fx + right.cx
    v_true = (vn * zl + right.offset[1] - left.offset[1]) / zr * right.fy + right.cy
    assert u_r.dtype == np.float32
    assert np.abs(u_r - u_true).max() < 3e-4 and np.abs(v_r - v_true).max() < 1e-4



def ray_box_arrays(uv, mask, stereo, loc, hwl, ry, edge_margin_px, min_incidence_cos):
    """The slab test as (N, P) arrays in float64 (the numpy formulation of the ray kernel)."""
    from geometry.boxes3d import matrix_from_ry

    left, _ = camera_offsets(stereo)
    origin = -left.offset
    direction = np.stack([(uv[..., 0] - left.cx) / left.fx, (uv[..., 1] - left.cy) / left.fy,
                          np.ones(uv.shape[:2])], -1)
    rot = matrix_from_ry(ry)
    o = np.einsum("nji,nj->ni", rot, origin[None] - loc)[:, None, :]
    d = np.einsum("nji,npj->npi", rot, direction)
    lo = np.stack([-hwl[:, 2] / 2, -hwl[:, 0], -hwl[:, 1] / 2], 1)[:, None, :]
    hi = np.stack([hwl[:, 2] / 2, np.zeros(len(hwl)), hwl[:, 1] / 2], 1)[:, None, :]
    with np.errstate(divide="ignore", invalid="ignore"):
        t1, t2 = (lo - o) / d, (hi - o) / d
    entry, leave = np.fmin(t1, t2), np.fmax(t1, t2)
    t_near, t_far = np.fmax.reduce(entry, -1), np.fmin.reduce(leave, -1)
    face = np.argmax(entry == t_near[..., None], -1)
    point = o + t_near[..., None] * d
    depth = origin[2] + t_near
    to_border = np.minimum(point - lo, hi - point)
    to_border[np.arange(3) == face[..., None]] = np.inf
    border_px = to_border.min(-1) * left.fx / np.maximum(depth + left.offset[2], 1e-6)
    incidence = np.abs(np.take_along_axis(d, face[..., None], -1)[..., 0]) / np.linalg.norm(d, axis=-1)
    hit = (mask & (t_near <= t_far) & (t_near > 0) & (point[..., 1] >= -hwl[:, 0:1] / 2)
           & (border_px >= edge_margin_px) & (incidence >= min_incidence_cos))
    return np.where(hit, depth, np.nan), hit


def test_ray_kernel_equals_the_slab_arrays() -> None:
    from geometry.pipeline.alignment import ray_box_depth

    rng = np.random.default_rng(10)
    n, p = 6, 400
    loc = np.stack([rng.uniform(-8, 8, n), rng.uniform(1.4, 1.8, n), rng.uniform(5, 40, n)], 1)
    hwl = np.stack([rng.uniform(1.4, 1.7, n), rng.uniform(1.5, 1.9, n), rng.uniform(3.5, 4.8, n)], 1)
    ry = rng.uniform(-np.pi, np.pi, n)
    # pixels around each box's projection: many hit it, some miss or fall in its top half
    cx = STEREO.P2[0, 2] + STEREO.P2[0, 0] * loc[:, 0] / loc[:, 2]
    cy = STEREO.P2[1, 2] + STEREO.P2[1, 1] * (loc[:, 1] - 0.5) / loc[:, 2]
    metre = STEREO.P2[0, 0] / loc[:, 2]
    uv = np.rint(np.stack([cx[:, None] + rng.uniform(-3, 3, (n, p)) * metre[:, None],
                           cy[:, None] + rng.uniform(-0.8, 0.8, (n, p)) * metre[:, None]], -1))
    mask = rng.random((n, p)) > 0.1
    for margin, cosine in ((0.0, 0.0), (1.5, 0.2)):
        depth, hit = ray_box_depth(uv, mask, STEREO, loc, hwl, ry, margin, cosine)
        ref_depth, ref_hit = ray_box_arrays(uv, mask, STEREO, loc, hwl, ry, margin, cosine)
        assert 0.2 < hit.mean() < 0.8
        np.testing.assert_array_equal(hit, ref_hit)
        np.testing.assert_allclose(depth[hit], ref_depth[hit], rtol=0, atol=1e-9)
        assert np.isnan(depth[~hit]).all()


def test_left_patch_kernel_equals_the_gathered_grey() -> None:
    from geometry.pipeline.surface_alignment import _left_patches, _zero_mean, grey_of

    rng = np.random.default_rng(11)
    rgb = (rng.random((H, W, 3)) * 255).astype(np.uint8)
    uv, _, mask, _ = _warp_scene(rng)
    uv[0, :5] = [[0, 150], [W - 1, H - 3], [1, 151], [W - 2, 200], [600, H - 1]]  # patches past the borders
    row0, rows, r = 148, H - 150, 2
    lz, lnorm = _left_patches(rgb, None, rows, row0, uv, mask, r)
    du, dv = np.meshgrid(np.arange(-r, r + 1), np.arange(-r, r + 1))
    ui = np.clip(uv[..., 0, None].astype(int) + du.ravel(), 0, W - 1)
    vi = np.clip(uv[..., 1, None].astype(int) + dv.ravel(), row0, row0 + rows - 1)
    ref_z, ref_norm = _zero_mean(grey_of(rgb[vi, ui].astype(np.float32).reshape(-1, 25, 3)).reshape(ui.shape))
    np.testing.assert_allclose(lz[mask], ref_z[mask], rtol=0, atol=2e-3)
    np.testing.assert_allclose(lnorm[mask], ref_norm[mask], rtol=1e-5, atol=1e-3)
    assert (lz[~mask] == 0).all()


def test_compiled_kernels_take_read_only_and_strided_arrays() -> None:
    # the kernels' signatures are fixed (C-contiguous, writable): the wrappers copy what is not
    from geometry.pipeline.alignment import photometric_cost, row_image

    rng = np.random.default_rng(9)
    img = row_image(cv2.GaussianBlur((rng.random((H, W, 3)) * 255).astype(np.uint8), (0, 0), 1.5), (140, H))
    uv, dz, mask, z = _warp_scene(rng)
    left = (rng.random(uv.shape[:2] + (3,)) * 255).astype(np.float32)
    plain = photometric_cost(None, img, uv, dz, mask, z, STEREO, left_values=left)
    frozen = [np.asfortranarray(a) for a in (uv, dz, mask, z, left)]
    for a in frozen:
        a.flags.writeable = False
    img.pixels.flags.writeable = False
    uv_f, dz_f, mask_f, z_f, left_f = frozen
    odd = photometric_cost(None, img, uv_f, dz_f, mask_f, z_f, STEREO, left_values=left_f)
    np.testing.assert_array_equal(odd[0], plain[0])
    np.testing.assert_array_equal(odd[1], plain[1])
