"""The closed loop compiled with numba (optional extra `fast`: pip install 'foxhunt[fast]').

`simulation.simulate(..., backend="numba")` runs here what it can: planner
gradient with criterion D, A or E, the plain EKF (no gate, no outliers), two UAVs (one range difference),
metrics only (no trajectories). Each run is one loop over k = 1..K in compiled
code, the runs in parallel over the cores (numba prange over runs). Each run
writes its per-step metric values; their exact sums (metrics.ExactSums) are
binned here too (`add_values_to`), to the same integers as ExactSums.add, so
the sums do not depend on the thread count or the slicing of the runs.

It is the numpy closed loop (simulation, planners.gradient, criteria,
estimators.ekf_update, motion.steer, metrics) written out for one run and two
UAVs, formula by formula in the same order, but for the turn limit, which is
applied to heading unit vectors instead of angles (no atan2, wrap, cos, sin:
the same headings up to rounding); tests/test_fastloop.py checks the metrics
against the numpy path to 1e-9. One thing is not written out: when a
clamped desired waypoint violates a constraint, the run stops here and is
handed back (`failed`), and the caller runs it again on the numpy path, whose
search for the nearest feasible heading then applies.
"""

from __future__ import annotations

import importlib.util
import math
import types

import numpy as np

CRITERION_CODES = {"D": 0, "A": 1, "E": 2}
_compiled = False  # numba is imported, and the kernels below jitted, on first use only (import takes ~0.5 s)


def available() -> bool:
    """Is numba installed (the optional extra `fast`)?"""
    return importlib.util.find_spec("numba") is not None


def supports(problem, planner: str, criterion: str, keep_trajectories: bool) -> bool:
    """Does closed_loop cover this configuration (else simulate runs it on numpy)? The plain EKF
    (no NIS gate, no outliers), the gradient planner with D, A or E, two UAVs, no trajectories."""
    setup = problem.estimation
    plain_ekf = setup.method == "ekf" and setup.gate is None and problem.world.outlier_fraction == 0.0
    return (plain_ekf and planner == "gradient" and criterion in CRITERION_CODES and problem.n_uav == 2
            and not keep_trajectories)


def _zone_margin(px, py, cos_h, sin_h, rad, sin_d, cos_d, ex, ey, standoff, nf_c, nf_r, has_area, area):
    """motion._zone_margin_cs for one waypoint; sin_d, cos_d of the loiter half turn."""
    sc, cs, cc, ss = sin_h * cos_d, cos_h * sin_d, cos_h * cos_d, sin_h * sin_d
    best = -math.inf
    for side in (1.0, -1.0):
        sin_a, cos_a = sc + side * cs, cc - side * ss
        sr = side * rad
        cx, cy = px - sr * sin_a, py + sr * cos_a
        m = math.inf
        if standoff > 0.0:
            dx, dy = cx - ex, cy - ey
            m = min(m, math.sqrt(dx * dx + dy * dy) - (standoff + rad))
        if nf_r.shape[0] > 0:
            mz = math.inf
            for z in range(nf_r.shape[0]):
                zx, zy = cx - nf_c[z, 0], cy - nf_c[z, 1]
                mz = min(mz, math.sqrt(zx * zx + zy * zy) - nf_r[z])
            m = min(m, mz - rad)
        if has_area:
            inside = min(min(cx - area[0], cy - area[1]), min(area[2] - cx, area[3] - cy)) - rad
            m = min(m, inside)
        best = max(best, m)
    return best


def _run_one(
    m, crit, est0, cov0, s0, cos0, sin0, info0, truth, dz2, step, cos_turn, sin_turn, full_turn, loiter_r, sin_half, cos_half,
    q, r, c, sigma, noise, has_zones, standoff, has_min, min_sep, has_max, max_sep, nf_c, nf_r,
    has_area, area, tol, values, failed,
):
    """Run m; its metrics into values[:, :, m] (4, K+1), or failed[m] = True if handed back."""
    kk = noise.shape[1]
    local = values[:, :, m]
    sx, sy, ch, sh = np.empty(2), np.empty(2), np.empty(2), np.empty(2)  # positions, heading unit vectors
    ux, uy, rr = np.empty(2), np.empty(2), np.empty(2)
    cos_t, sin_t, gx, gy = np.empty(2), np.empty(2), np.empty(2), np.empty(2)
    w_info = 1.0 / r  # R^-1 for the 1x1 R
    ex, ey = est0[0], est0[1]
    pa, pb, pd = cov0[0], cov0[1], cov0[2]
    ja, jb, jd = info0[0], info0[1], info0[2]
    for i in range(2):
        sx[i], sy[i], ch[i], sh[i] = s0[i, 0], s0[i, 1], cos0[i], sin0[i]
    ok = True
    e0, e1 = ex - truth[0], ey - truth[1]
    det_p = pa * pd - pb * pb
    local[0, 0] = e0 * e0 + e1 * e1
    local[1, 0] = (ja + jd) / (ja * jd - jb * jb)
    local[2, 0] = (pd * e0 * e0 - 2.0 * pb * e0 * e1 + pa * e1 * e1) / det_p
    local[3, 0] = math.sqrt(pa + pd)
    for k in range(1, kk + 1):
        # P^- = P + Q
        if q != 0.0:
            pa, pd = pa + q, pd + q
        # ---- planner gradient: -dJ/ds^i at s_{k-1}, H at the estimate
        for i in range(2):
            dx, dy = ex - sx[i], ey - sy[i]
            rr[i] = math.sqrt(dx * dx + dy * dy + dz2[i])
            ux[i], uy[i] = dx / rr[i], dy / rr[i]
        h0, h1 = ux[0] - ux[1], uy[0] - uy[1]
        g0, g1 = pa * h0 + pb * h1, pb * h0 + pd * h1
        s_in = h0 * g0 + h1 * g1 + r
        q0, q1 = g0 / s_in, g1 / s_in
        a, bb, d = pa - g0 * q0, pb - 0.5 * (g0 * q1 + g1 * q0), pd - g1 * q1  # P+
        if crit == 0:  # D: det P+ P+^-1
            det = a * d - bb * bb
            d00, d01, d11 = det * (d / det), det * (-bb / det), det * (a / det)
        elif crit == 1:  # A: I
            d00, d01, d11 = 1.0, 0.0, 1.0
        else:  # E: v v^T, linalg.eig2_max
            half_pr = 0.5 * (a - d)
            rad = math.hypot(half_pr, bb)
            lam = 0.5 * (a + d) + rad
            if half_pr >= 0:
                v0, v1 = lam - d, bb
            else:
                v0, v1 = bb, lam - a
            nv = math.sqrt(v0 * v0 + v1 * v1)
            if nv == 0.0:
                v0, v1 = 1.0, 0.0
            else:
                v0, v1 = v0 / nv, v1 / nv
            d00, d01, d11 = v0 * v0, v0 * v1, v1 * v1
        pd00, pd01 = a * d00 + bb * d01, a * d01 + bb * d11
        pd10, pd11 = bb * d00 + d * d01, bb * d01 + d * d11
        w00, w01, w11 = pd00 * a + pd01 * bb, pd00 * bb + pd01 * d, pd10 * bb + pd11 * d
        bw0, bw1 = (h0 * w00 + h1 * w01) / r, (h0 * w01 + h1 * w11) / r
        for i in range(2):
            cx, cy = (bw0, bw1) if i == 0 else (-bw0, -bw1)
            uc = ux[i] * cx + uy[i] * cy
            gx[i] = 2.0 * ((cx - ux[i] * uc) / rr[i])
            gy[i] = 2.0 * ((cy - uy[i] * uc) / rr[i])
        # ---- steer: clamp to the turn arc, check the clamped waypoints
        for i in range(2):
            # motion.clamp_heading on unit vectors: -g/|g| if within the turn arc of the
            # current heading, else the current heading turned by +-omega_max T towards it
            # (no atan2, wrap, cos, sin); where g = 0 the heading is kept.
            if gx[i] == 0.0 and gy[i] == 0.0:
                cos_t[i], sin_t[i] = ch[i], sh[i]
                continue
            gn = math.hypot(gx[i], gy[i])
            dx, dy = -gx[i] / gn, -gy[i] / gn
            if full_turn[i] or ch[i] * dx + sh[i] * dy >= cos_turn[i]:
                cos_t[i], sin_t[i] = dx, dy
            else:
                side = 1.0 if ch[i] * dy - sh[i] * dx > 0.0 else -1.0  # exactly behind: right, as wrap(pi) = -pi
                tx = ch[i] * cos_turn[i] - side * sh[i] * sin_turn[i]
                ty = sh[i] * cos_turn[i] + side * ch[i] * sin_turn[i]
                tn = math.hypot(tx, ty)  # keeps |(cos, sin)| = 1 over many turning steps
                cos_t[i], sin_t[i] = tx / tn, ty / tn
        wx0, wy0 = sx[0] + step[0] * cos_t[0], sy[0] + step[0] * sin_t[0]
        wx1, wy1 = sx[1] + step[1] * cos_t[1], sy[1] + step[1] * sin_t[1]
        if has_zones:
            m0 = _zone_margin(wx0, wy0, cos_t[0], sin_t[0], loiter_r[0], sin_half[0], cos_half[0], ex, ey,
                              standoff, nf_c, nf_r, has_area, area)
            m1 = _zone_margin(wx1, wy1, cos_t[1], sin_t[1], loiter_r[1], sin_half[1], cos_half[1], ex, ey,
                              standoff, nf_c, nf_r, has_area, area)
            if not (m0 >= -tol and m1 >= -tol):
                ok = False
        if has_min or has_max:
            dx, dy = wx0 - wx1, wy0 - wy1
            dd = math.sqrt(dx * dx + dy * dy)
            if has_min and not (dd - min_sep >= -tol):
                ok = False
            if has_max and not (max_sep - dd >= -tol):
                ok = False
        if not ok:
            break
        ch[0], sh[0], ch[1], sh[1] = cos_t[0], sin_t[0], cos_t[1], sin_t[1]
        sx[0], sy[0], sx[1], sy[1] = wx0, wy0, wx1, wy1
        # ---- measure at the truth: z = (r1 - r2) + c (n1 - n2)
        for i in range(2):
            dx, dy = truth[0] - sx[i], truth[1] - sy[i]
            rr[i] = math.sqrt(dx * dx + dy * dy + dz2[i])
            ux[i], uy[i] = dx / rr[i], dy / rr[i]
        z = (rr[0] - rr[1]) + c * (sigma * noise[m, k - 1, 0] - sigma * noise[m, k - 1, 1])
        ht0, ht1 = ux[0] - ux[1], uy[0] - uy[1]
        # ---- EKF update at the new positions (estimators.ekf_update, linalg._joseph_update_2x1)
        for i in range(2):
            dx, dy = ex - sx[i], ey - sy[i]
            rr[i] = math.sqrt(dx * dx + dy * dy + dz2[i])
            ux[i], uy[i] = dx / rr[i], dy / rr[i]
        h0, h1 = ux[0] - ux[1], uy[0] - uy[1]
        nu = z - (rr[0] - rr[1])
        g0, g1 = pa * h0 + pb * h1, pb * h0 + pd * h1
        s_in = h0 * g0 + h1 * g1 + r
        k0, k1 = g0 / s_in, g1 / s_in
        ex, ey = ex + k0 * nu, ey + k1 * nu
        a00, a01, a10, a11 = 1.0 - k0 * h0, -k0 * h1, -k1 * h0, 1.0 - k1 * h1
        ap00, ap01 = a00 * pa + a01 * pb, a00 * pb + a01 * pd
        ap10, ap11 = a10 * pa + a11 * pb, a10 * pb + a11 * pd
        rk0, rk1 = r * k0, r * k1
        na = ap00 * a00 + ap01 * a01 + rk0 * k0
        nb = 0.5 * ((ap00 * a10 + ap01 * a11) + (ap10 * a00 + ap11 * a01)) + rk0 * k1
        nd = ap10 * a10 + ap11 * a11 + rk1 * k1
        pa, pb, pd = na, nb, nd
        # ---- information at the truth and the metrics
        wh = w_info * ht0
        ja, jb, jd = ja + wh * ht0, jb + wh * ht1, jd + w_info * ht1 * ht1
        e0, e1 = ex - truth[0], ey - truth[1]
        local[0, k] = e0 * e0 + e1 * e1
        local[1, k] = (ja + jd) / (ja * jd - jb * jb)
        local[2, k] = (pd * e0 * e0 - 2.0 * pb * e0 * e1 + pa * e1 * e1) / (pa * pd - pb * pb)
        local[3, k] = math.sqrt(pa + pd)
    if not ok:
        failed[m] = True


def _closed_loop(
    crit, est0, cov0, s0, cos0, sin0, info0, truth, dz2, step, cos_turn, sin_turn, full_turn, loiter_r, sin_half, cos_half,
    q, r, c, sigma, noise, has_zones, standoff, has_min, min_sep, has_max, max_sep, nf_c, nf_r,
    has_area, area, tol,
):
    m_runs, kk = noise.shape[0], noise.shape[1]
    values = np.empty((4, kk + 1, m_runs))
    failed = np.zeros(m_runs, dtype=np.bool_)
    for m in _prange(m_runs):
        _run_one(
            m, crit, est0, cov0, s0, cos0, sin0, info0, truth, dz2, step, cos_turn, sin_turn, full_turn, loiter_r, sin_half, cos_half,
            q, r, c, sigma, noise, has_zones, standoff, has_min, min_sep, has_max, max_sep, nf_c, nf_r,
            has_area, area, tol, values, failed,
        )
    return values, failed


def _exponent_range(values):
    """Smallest and largest frexp exponent of the nonzero values (rows, slots, M), and
    whether all are finite."""
    rows, slots, m_runs = values.shape
    lo = np.full(rows * slots, 10_000)
    hi = np.full(rows * slots, -10_000)
    finite = np.ones(rows * slots, dtype=np.bool_)
    for rk in _prange(rows * slots):
        r, k = rk // slots, rk % slots
        for i in range(m_runs):
            x = values[r, k, i]
            if not math.isfinite(x):
                finite[rk] = False
            elif x != 0.0:
                e = math.frexp(x)[1]
                lo[rk], hi[rk] = min(lo[rk], e), max(hi[rk], e)
    return lo.min(), hi.max(), finite.all()


def _bin_values(values, e_lo, span, half):
    """metrics.ExactSums.add's binning for all slots at once: values (rows, slots, M) ->
    hi, lo (rows, slots, span) int64 sums of q >> half and q & (2^half - 1), q = mant 2^53,
    bin e - e_lo for the frexp exponent e."""
    rows, slots, m_runs = values.shape
    hi = np.zeros((rows, slots, span), dtype=np.int64)
    lo = np.zeros((rows, slots, span), dtype=np.int64)
    mask = (1 << half) - 1
    for rk in _prange(rows * slots):
        r, k = rk // slots, rk % slots
        for i in range(m_runs):
            x = values[r, k, i]
            if x != 0.0:
                mant, e = math.frexp(x)
                q = np.int64(mant * 9007199254740992.0)  # 2^53: exact
                hi[r, k, e - e_lo] += q >> half
                lo[r, k, e - e_lo] += q & mask
    return hi, lo


def add_values_to(sums, values: np.ndarray) -> bool:
    """metrics.MetricSums.from_values(values) added into sums.exact, the binning compiled.

    values (4, K+1, M) as closed_loop returns them; the same integers as
    ExactSums.add, so the same bits. Returns False, adding nothing, if a value
    is not finite (ExactSums.add handles those)."""
    _compile()
    parallel = values.shape[-1] >= PARALLEL_FROM
    e_lo, e_hi, finite = (_exponent_range if parallel else _exponent_range_serial)(values)
    if not finite:
        return False
    if e_lo > e_hi:  # all zero
        return True
    half = sums.exact._HALF
    hi, lo = (_bin_values if parallel else _bin_values_serial)(values, e_lo, e_hi - e_lo + 1, half)
    sums.exact.add_binned(hi, lo, e_lo + 1073)
    return True


_prange = range


def _compile() -> None:
    """Replace the kernels by their numba versions (compiled on the first call, cached on disk)."""
    global _compiled, _prange, _zone_margin, _run_one, _closed_loop, _closed_loop_serial
    global _exponent_range, _exponent_range_serial, _bin_values, _bin_values_serial
    if _compiled:
        return
    if not available():
        raise RuntimeError("backend 'numba' needs the optional extra: pip install 'foxhunt[fast]'")
    import numba

    _prange = numba.prange
    _zone_margin = numba.njit(cache=True)(_zone_margin)
    _run_one = numba.njit(cache=True)(_run_one)
    # The serial variants are compiled from copies named *_serial: numba names its on-disk
    # cache entries after the function's qualified name (not the parallel flag), so a copy
    # has entries of its own and never loads the parallel variant's machine code.
    _closed_loop_serial = numba.njit(cache=True)(_serial_copy(_closed_loop))  # prange is range here
    _closed_loop = numba.njit(parallel=True, cache=True)(_closed_loop)
    _exponent_range_serial = numba.njit(cache=True)(_serial_copy(_exponent_range))
    _exponent_range = numba.njit(parallel=True, cache=True)(_exponent_range)
    _bin_values_serial = numba.njit(cache=True)(_serial_copy(_bin_values))
    _bin_values = numba.njit(parallel=True, cache=True)(_bin_values)
    _compiled = True


def _serial_copy(fn):
    """fn's code under the name fn_serial (its own numba cache entries)."""
    copy = types.FunctionType(fn.__code__, fn.__globals__, f"{fn.__name__}_serial", fn.__defaults__, fn.__closure__)
    copy.__qualname__ = f"{fn.__qualname__}_serial"
    return copy


_closed_loop_serial, _exponent_range_serial, _bin_values_serial = _closed_loop, _exponent_range, _bin_values
PARALLEL_FROM = 256  # runs; below, waking the worker threads costs more than it saves


def closed_loop(problem, criterion: str, std_normal: np.ndarray, tol: float):
    """Per-run metrics of the runs whose standard normal TOA draws are std_normal (M, K, 2).

    Returns values (4, K+1, M): |e_k|^2, trace J_k^-1, NEES_k, sqrt trace P_k of
    each run (metrics.MetricSums.from_values order), and failed (M,) bool: the
    runs handed back to the numpy path (their values are meaningless).
    """
    _compile()
    world, setup = problem.world, problem.estimation
    fl, cons = world.fleet, world.constraints
    p0 = setup.prior_cov
    d = p0[0, 0] * p0[1, 1] - p0[0, 1] * p0[1, 0]
    info0 = np.array([p0[1, 1] / d, -p0[0, 1] / d, p0[0, 0] / d])  # linalg.inv2
    area = np.zeros(4) if cons.area is None else np.asarray(cons.area, dtype=float).reshape(4)
    kernel = _closed_loop if len(std_normal) >= PARALLEL_FROM else _closed_loop_serial
    values, failed = kernel(
        CRITERION_CODES[criterion],
        np.asarray(setup.prior_mean, dtype=float),
        np.array([p0[0, 0], p0[0, 1], p0[1, 1]]),
        np.asarray(world.positions0, dtype=float),
        np.cos(world.headings0),
        np.sin(world.headings0),
        info0,
        np.asarray(world.truth, dtype=float),
        (fl.altitude - world.emitter_altitude) ** 2,
        np.asarray(fl.step_length, dtype=float),
        np.cos(fl.max_turn),
        np.sin(fl.max_turn),
        np.asarray(fl.max_turn) >= np.pi,
        np.asarray(fl.loiter_radius, dtype=float),
        np.sin(fl.loiter_half_turn),  # as motion._zone_margin_cs computes them
        np.cos(fl.loiter_half_turn),
        float(setup.process_noise),
        float(world.model.noise_cov()[0, 0]),
        float(world.model.c),
        float(world.model.sigma_toa),
        std_normal,
        cons.has_zones,
        float(cons.standoff or 0.0),
        cons.min_separation is not None,
        float(cons.min_separation or 0.0),
        cons.max_separation is not None,
        float(cons.max_separation or 0.0),
        np.asarray(cons.no_fly_centers, dtype=float).reshape(-1, 2),
        np.asarray(cons.no_fly_radii, dtype=float),
        cons.area is not None,
        area,
        float(tol),
    )
    return values, failed
