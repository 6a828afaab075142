"""The 3D solves' Levenberg-Marquardt loops, compiled with numba, one object (row) at a time: the
box solver's (:mod:`geometry.pipeline.box_solver`) and the width/length fit's
(:mod:`geometry.pipeline.dimension_fit`).

The solve is a 4-parameter problem with 8 residuals per object, iterated up to 30 times per pass
and repeated for correspondence passes, tie retries and the keypoint-free check: in numpy each
iteration was some twenty calls on (N, 8, 4) arrays, whose Python overhead was most of the
estimator's time. Here a row's iterations run in compiled code. The model is the one documented
in :mod:`geometry.pipeline.box_solver` (state ``(x, y, z, theta)``, slots 0-6 in normalised image
coordinates, slot 7 the viewpoint); the 4 x 4 normal equations are solved by Gaussian elimination
with partial pivoting. Compiled at import or loaded from numba's cache
(:mod:`geometry.pipeline.compiled`).
"""

from __future__ import annotations

import math

import numpy as np

from geometry.boxes3d import CORNER_SIGNS
from geometry.pipeline.compiled import njit

_ROWS, _ROWS3 = "float64[:, ::1]", "float64[:, :, ::1]"
_EXTREMES = f"int64[:, ::1]({_ROWS}, {_ROWS3}, float64[::1], float64[::1])"
_RESIDUALS = f"Tuple(({_ROWS}, {_ROWS3}))({_ROWS}, {_ROWS3}, {_ROWS}, {_ROWS}, float64[::1], {_ROWS}, float64)"
_LM = (f"Tuple(({_ROWS}, boolean[::1], int64[::1]))({_ROWS}, boolean[::1], boolean[::1], {_ROWS3}, int64[:, ::1], "
       f"boolean, {_ROWS}, {_ROWS}, float64[::1], {_ROWS}, float64[::1], float64[::1], float64, int64, float64, float64)")
_V_SLOT = (False, True, False, True, False, False, False)  # slots that measure v (the others u)
_TWO_PI = 2.0 * math.pi


@njit(inline="always")
def _wrap(a):
    """Angle wrapped to [-pi, pi) (:func:`geometry.boxes3d.wrap_angle`)."""
    return (a + math.pi) % _TWO_PI - math.pi


@njit
def _row_extremes(state, local, lo, ro, out):
    """Slots 0-5 of one row: the corners that are extreme in the left and right images (the first
    one on ties, as ``argmin``)."""
    c, s = math.cos(state[3]), math.sin(state[3])
    ul_min = ul_max = ur_min = ur_max = v_top = v_bottom = 0.0
    for k in range(8):
        a, b, d = local[k, 0], local[k, 1], local[k, 2]
        x = state[0] + c * a + s * d
        z = state[2] - s * a + c * d
        z_l = z + lo[2]
        u_l = (x + lo[0]) / z_l
        v_l = (state[1] + b + lo[1]) / z_l
        u_r = (x + ro[0]) / (z + ro[2])
        if k == 0 or u_l < ul_min:
            ul_min, out[0] = u_l, k
        if k == 0 or u_l > ul_max:
            ul_max, out[2] = u_l, k
        if k == 0 or u_r < ur_min:
            ur_min, out[4] = u_r, k
        if k == 0 or u_r > ur_max:
            ur_max, out[5] = u_r, k
        if k < 4 and (k == 0 or v_l > v_bottom):
            v_bottom, out[3] = v_l, k
        if k >= 4 and (k == 4 or v_l < v_top):
            v_top, out[1] = v_l, k


@njit(_EXTREMES)
def extreme_rows(state, local, lo, ro):
    out = np.zeros((state.shape[0], 6), np.int64)
    for i in range(state.shape[0]):
        _row_extremes(state[i], local[i], lo, ro, out[i])
    return out


@njit
def _row_residuals(state, sel, meas, mask, alpha, offs, weight, res, jac):
    """Residuals (8,) and Jacobian (8, 4) of one row; ``sel`` (7, 3) the slots' object-frame corners."""
    c, s = math.cos(state[3]), math.sin(state[3])
    for k in range(7):
        a, b, d = sel[k, 0], sel[k, 1], sel[k, 2]
        # X = x + c a + s d, Z = z - s a + c d, so dX/dtheta = Z - z and dZ/dtheta = -(X - x)
        x_rel = a * c + d * s
        z_rel = d * c - a * s
        inv_z = 1.0 / (state[2] + z_rel + offs[k, 2])
        if _V_SLOT[k]:
            pred = (state[1] + b + offs[k, 1]) * inv_z
            jac[k, 0], jac[k, 1] = 0.0, inv_z
            jac[k, 3] = (pred * x_rel) * inv_z
        else:
            pred = (state[0] + x_rel + offs[k, 0]) * inv_z
            jac[k, 0], jac[k, 1] = inv_z, 0.0
            jac[k, 3] = (z_rel + pred * x_rel) * inv_z
        jac[k, 2] = -pred * inv_z
        res[k] = pred - meas[k]
    x, z = state[0], state[2]
    r2 = x * x + z * z
    res[7] = weight * _wrap(state[3] - math.atan2(x, z) - alpha)
    jac[7, 0], jac[7, 1], jac[7, 2], jac[7, 3] = -weight * z / r2, 0.0, weight * x / r2, weight
    for k in range(8):
        res[k] *= mask[k]
        for j in range(4):
            jac[k, j] *= mask[k]


@njit(_RESIDUALS)
def residual_rows(state, sel, meas, mask, alpha, offs, weight):
    n = state.shape[0]
    res = np.empty((n, 8))
    jac = np.empty((n, 8, 4))
    for i in range(n):
        _row_residuals(state[i], sel[i], meas[i], mask[i], alpha[i], offs, weight, res[i], jac[i])
    return res, jac


@njit
def _evaluate(state, local, idx, dynamic, meas, mask, alpha, offs, lo, ro, weight, sel, res, jac):
    """The model at ``state``: with ``dynamic`` the extreme corners are re-read first (into ``idx``)."""
    if dynamic:
        _row_extremes(state, local, lo, ro, idx)
    for k in range(7):
        for j in range(3):
            sel[k, j] = local[idx[k], j]
    _row_residuals(state, sel, meas, mask, alpha, offs, weight, res, jac)
    total = 0.0
    for k in range(8):
        total += res[k] * res[k]
    return total


@njit
def _solve4(a, rhs, out):
    """out = a^-1 rhs for a 4 x 4 ``a`` (overwritten), by elimination with partial pivoting;
    NaN where ``a`` is singular."""
    b = rhs.copy()
    for col in range(4):
        piv = col
        for r in range(col + 1, 4):
            if abs(a[r, col]) > abs(a[piv, col]):
                piv = r
        if a[piv, col] == 0.0:
            out[:] = np.nan
            return
        if piv != col:
            for j in range(4):
                a[col, j], a[piv, j] = a[piv, j], a[col, j]
            b[col], b[piv] = b[piv], b[col]
        for r in range(col + 1, 4):
            f = a[r, col] / a[col, col]
            for j in range(col, 4):
                a[r, j] -= f * a[col, j]
            b[r] -= f * b[col]
    for r in range(3, -1, -1):
        acc = b[r]
        for j in range(r + 1, 4):
            acc -= a[r, j] * out[j]
        out[r] = acc / a[r, r]


@njit(_LM)
def lm_rows(state, active, free, local, corner_idx, dynamic, meas, mask, alpha, offs, lo, ro, weight,
            max_iterations, step_tolerance, cost_rtol):
    """Levenberg-Marquardt on each active row; returns state (N, 4), converged (N,), iterations (N,)."""
    n = state.shape[0]
    converged = np.zeros(n, np.bool_)
    iters = np.zeros(n, np.int64)
    sel = np.empty((7, 3))
    res, jac = np.empty(8), np.empty((8, 4))
    res_t, jac_t = np.empty(8), np.empty((8, 4))
    a, g, step, trial = np.empty((4, 4)), np.empty(4), np.empty(4), np.empty(4)
    idx = np.empty(7, np.int64)
    for i in range(n):
        if not active[i]:
            continue
        idx[:] = corner_idx[i]
        x = state[i]
        cost = _evaluate(x, local[i], idx, dynamic, meas[i], mask[i], alpha[i], offs, lo, ro, weight, sel, res, jac)
        lam = 1e-5  # near Gauss-Newton: the start is usually in the quadratic basin
        for _ in range(max_iterations):
            # normal equations of the free components; a fixed component's row is the identity
            for p in range(4):
                g[p] = 0.0
                for q in range(4):
                    a[p, q] = 0.0
                if not free[p]:
                    a[p, p] = 1.0
                    continue
                for k in range(8):
                    g[p] += jac[k, p] * res[k]
                for q in range(4):
                    if free[q]:
                        for k in range(8):
                            a[p, q] += jac[k, p] * jac[k, q]
            for p in range(4):
                if free[p]:
                    a[p, p] += lam * max(a[p, p], 1e-12)
            _solve4(a, g, step)
            largest = 0.0
            for p in range(4):
                step[p] = -step[p]
                trial[p] = x[p] + step[p]
                largest = max(largest, abs(step[p]))
            trial[3] = _wrap(trial[3])
            cost_t = _evaluate(trial, local[i], idx, dynamic, meas[i], mask[i], alpha[i], offs, lo, ro, weight,
                               sel, res_t, jac_t)
            better = np.isfinite(cost_t) and cost_t <= cost and trial[2] + lo[2] > 0.1
            if better:
                x[:] = trial
                res[:] = res_t
                jac[:] = jac_t
            done = (largest < step_tolerance or (better and (cost - cost_t <= cost_rtol * cost))
                    or (better and cost_t < 1e-30))
            lam = lam * 0.1 if better else lam * 10.0
            # a damping this large means no descent direction is left: the cost is at its minimum
            done = done or lam > 1e10
            iters[i] += 1
            if better:
                cost = cost_t
            if done:
                converged[i] = True
                break
    return state, converged, iters


_FIT = (f"{_ROWS}({_ROWS}, {_ROWS}, {_ROWS}, {_ROWS}, int64[::1], float64[::1], {_ROWS}, float64[::1], float64[::1], "
        f"{_ROWS}, float64[::1], int64)")
# bottom corners 0-3 as multiples of (l/2, w/2) (numba freezes global arrays as constants)
_SX, _SZ = np.ascontiguousarray(CORNER_SIGNS[:4, 0]), np.ascontiguousarray(CORNER_SIGNS[:4, 2])


@njit
def _fit_residuals(p, prior, meas, mask, corner, z_corner, offsets, fx, cx, prior_scale, res):
    """The width/length fit's residuals (7,) of one row (:mod:`geometry.pipeline.dimension_fit`):
    u_l, u_r, u'_l, u'_r, keypoint u (pixels, masked), the two prior terms."""
    c, s = math.cos(p[1]), math.sin(p[1])
    half_l, half_w = 0.5 * math.exp(p[3]), 0.5 * math.exp(p[2])
    a0, d0 = half_l * _SX[corner], half_w * _SZ[corner]
    for cam in range(2):
        lo, hi, at_corner = np.inf, -np.inf, 0.0
        for k in range(4):
            da, dd = half_l * _SX[k] - a0, half_w * _SZ[k] - d0
            x = p[0] + c * da + s * dd
            z = z_corner - s * da + c * dd
            u = fx[cam] * (x + offsets[cam, 0]) / (z + offsets[cam, 2]) + cx[cam]
            lo, hi = min(lo, u), max(hi, u)
            if k == corner:
                at_corner = u
        res[2 * cam] = (lo - meas[2 * cam]) * mask[2 * cam]
        res[2 * cam + 1] = (hi - meas[2 * cam + 1]) * mask[2 * cam + 1]
        if cam == 0:
            res[4] = (at_corner - meas[4]) * mask[4]
    res[5] = prior_scale[0] * (p[2] - prior[0])
    res[6] = prior_scale[1] * (p[3] - prior[1])
    total = 0.0
    for k in range(7):
        total += res[k] * res[k]
    return total


@njit(_FIT)
def fit_rows(params, prior, meas, mask, corner, z_corner, offsets, fx, cx, prior_scale, steps, max_iterations):
    """Levenberg-Marquardt with a forward-difference Jacobian on each row; returns params (N, 4)."""
    res, res_t, probe_res = np.empty(7), np.empty(7), np.empty(7)
    jac = np.empty((7, 4))
    a, g, step, trial, probe = np.empty((4, 4)), np.empty(4), np.empty(4), np.empty(4), np.empty(4)
    for i in range(params.shape[0]):
        p = params[i]
        args = (prior[i], meas[i], mask[i], corner[i], z_corner[i], offsets, fx, cx, prior_scale[i])
        cost = _fit_residuals(p, *args, res)
        if not np.isfinite(cost):
            continue
        lam = 1e-3
        for _ in range(max_iterations):
            for j in range(4):
                probe[:] = p
                probe[j] += steps[j]
                _fit_residuals(probe, *args, probe_res)
                for k in range(7):
                    jac[k, j] = (probe_res[k] - res[k]) / steps[j]
            for r in range(4):
                g[r] = 0.0
                for k in range(7):
                    g[r] += jac[k, r] * res[k]
                for q in range(4):
                    total = 0.0
                    for k in range(7):
                        total += jac[k, r] * jac[k, q]
                    a[r, q] = total
            for r in range(4):
                a[r, r] += lam * max(a[r, r], 1e-9)
            _solve4(a, g, step)
            largest = 0.0
            for r in range(4):
                trial[r] = p[r] - step[r]
                largest = max(largest, abs(step[r]) / steps[r])
            cost_t = _fit_residuals(trial, *args, res_t)
            better = np.isfinite(cost_t) and cost_t < cost
            if better:
                p[:] = trial
                res[:] = res_t
            stop = (better and largest < 1e-2) or (better and cost - cost_t <= 1e-9 * cost) or lam > 1e8
            lam = lam * 0.3 if better else lam * 10.0
            if better:
                cost = cost_t
            if stop:
                break
    return params
