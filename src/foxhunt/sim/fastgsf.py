"""The Gaussian-sum filter's closed loop compiled with numba (`--backend numba` with `[estimator] method = "gsf"`).

sim.fastloop compiles the plain EKF's loop; this module compiles the loop of the default estimator,
estimators.mixture's Gaussian-sum filter, for the planners gradient and search with criterion D, A
or E, two or three UAVs (one or two range differences), metrics only (no trajectories). Each run is
one loop over k = 1..K in compiled code, the runs in parallel over the cores (numba prange), its
per-step metric values binned by fastloop.add_values_to as the EKF kernel's are.

The kernel is the numpy closed loop written out for one run: loop.simulate's step, the planner
(planners.gradient and criteria.criterion_gradient, or planners.search_headings), motion's clamp to
the turn arc and its feasibility check, the TDOA measurement, and mixture.gsf_update with its
predict: a run of one Gaussian not due for the nonlinearity test is updated by the EKF; any other
run is collapsed (mixture.collapse), split in rounds (mixture.split, the children ordered as
mixture._children orders them), its components updated by the EKF, reweighed and pruned
(mixture.reweigh), and its moments taken (mixture.flat_moments), the same operations on the same
numbers in the same order but for sums over a run's components (numpy's reductions may pair them),
the 2x2 solves and the eigenvectors of mixture.shape for two range differences (closed forms here,
LAPACK there): those agree to rounding, and tests/test_fastgsf.py checks the metric sums against the
numpy path to 1e-9. The split sizes (mixture.split_offsets per half level) are computed by
mixture's own code before the kernel runs, as is the prior's grid (mixture.prior_split).

As in sim.fastloop, what the kernel does not write out hands the run back to numpy (`failed`),
which runs it again from the start: a clamped waypoint (gradient) or the search's best candidate
that violates a constraint (numpy's feasible-heading search, motion.steer, then applies); a range
difference beyond its baseline (numpy's rejection of the impossible ones); an update that is not
finite (numpy keeps the predicted state and flags it degenerate).

What the kernel reads of a Problem is `gsf_inputs`; PROBLEM_FIELDS says, as fastloop's table does,
for every Problem field whether it is read, refused or irrelevant here: a modelled position error
(GNSS noise or bias), clock offsets, a reference emitter, an unknown height, outliers or a gate make
`supports` False, so simulate runs those on numpy.
"""

from __future__ import annotations

import hashlib
import math
from pathlib import Path
from typing import NamedTuple

import numpy as np

from foxhunt import closed_forms
from foxhunt.estimators import mixture
from foxhunt.linalg import inv2
from foxhunt.sim import fastloop
from foxhunt.sim.fastloop import REFUSED, FieldUse, _f64, _irrelevant, _read, _refused

PLANNER_CODES = {"gradient": 0, "search": 1}
FASTLOOP_SHA256 = "0da2751575055d72b993c1947d445cee7167417492cd8bc4f67bcc071c34d331"
LEVELS = 24  # mixture._children's split sizes: levels 0.5, 1, ..., 12 (min(level, 12); eta > split: >= 0.5)
_compiled = False

_NOT_SEARCH = "options of the horizon and mission planners; the kernel runs gradient and search"

# fastloop's table, but for what the Gaussian-sum filter's kernel reads besides (the filter's
# parameters, the search's options, two or three UAVs).
PROBLEM_FIELDS: dict[str, FieldUse] = {
    **fastloop.PROBLEM_FIELDS,
    "world.fleet.speed": _read("fleet.step, fleet.loiter_radius; its length N must be 2 or 3 (supports)"),
    "world.model.altitudes": _read("fleet.dz2, fleet.gap2 (the model must be a TdoaModel: supports)"),
    "estimation.method": _refused("gsf", "the kernel's filter is the Gaussian-sum filter (fastloop has the EKF)"),
    "estimation.params": _read("filt: split, merge, turn, reach, prune, recheck, max_splits, max_components, grid"),
    "planner_options.grid": _read("loop.arc: the search's headings per turn arc"),
    "planner_options.sweeps": _read("loop.sweeps: the search's passes over three UAVs"),
    "planner_options.horizon": _irrelevant(_NOT_SEARCH),
    "planner_options.iterations": _irrelevant(_NOT_SEARCH),
}


def supports(problem, planner: str, criterion: str, keep_trajectories: bool) -> bool:
    """Does closed_loop cover this configuration (else simulate runs it on numpy)? Every REFUSED field
    of PROBLEM_FIELDS at its required value (the Gaussian-sum filter; no gate, outliers, position
    errors, clock offsets, reference emitter or unknown height), two or three UAVs measuring plain
    TDOA, the static emitter's isotropic 2-D random walk, planner gradient or search with D, A or E,
    no trajectories."""
    if problem.estimation.method != "gsf":  # before the table: another method's params are no GsfParams
        return False
    refused_ok = all(
        fastloop._is(fastloop.field_value(problem, path), use.required)
        for path, use in PROBLEM_FIELDS.items()
        if use.kind == REFUSED
    )
    transition = problem.estimation.transition
    return (
        refused_ok
        and isinstance(problem.estimation.params, mixture.GsfParams)
        and problem.world.model.plain
        and problem.n_uav in (2, 3)
        and planner in PLANNER_CODES
        and criterion in fastloop.CRITERION_CODES
        and not keep_trajectories
        and transition.static
        and transition.ndim == 2
        and fastloop._isotropic(transition.covar(problem.world.dt))
    )


# ------------------------------------------------------------------ what the kernel reads


class GsfFleet(NamedTuple):
    """The N UAVs; every field is (N,) but positions0 (N, 2)."""

    positions0: np.ndarray  # s_0 [m]
    headings0: np.ndarray  # psi_0 [rad]
    dz2: np.ndarray  # (z^i - z_e)^2 [m^2]
    gap2: np.ndarray  # (z^1 - z^i)^2 [m^2], the vertical part of the squared baseline to UAV 1
    step: np.ndarray  # v T [m]
    max_turn: np.ndarray  # omega_max T [rad]
    half_arc: np.ndarray  # min(omega_max T, pi) [rad], the search's arc half-width
    loiter_radius: np.ndarray  # [m] (motion.Fleet.loiter_radius)
    sin_half: np.ndarray  # sin(Delta / 2) (motion.Fleet.loiter_half_turn)
    cos_half: np.ndarray  # cos(Delta / 2)
    cos0: np.ndarray  # cos psi_0
    sin0: np.ndarray  # sin psi_0
    cos_turn: np.ndarray  # cos(omega_max T)
    sin_turn: np.ndarray  # sin(omega_max T)
    full_turn: np.ndarray  # bool: omega_max T >= pi, every heading is within reach


class GsfLoop(NamedTuple):
    """The planner, the measurements and the bound."""

    criterion: int  # fastloop.CRITERION_CODES
    planner: int  # PLANNER_CODES
    arc: np.ndarray  # (G,) linspace(-1, 1, G): the search's grid across the arc
    sweeps: int  # the search's coordinate-wise passes (N = 3)
    steps: int  # K
    truth: np.ndarray  # (2,) [m]
    prior_mean: np.ndarray  # (2,) [m]
    prior_cov: np.ndarray  # (3,) P_0 entries 00, 01, 11 [m^2]
    prior_info: np.ndarray  # (4,) J_0 = P_0^-1 entries 00, 01, 10, 11 [1/m^2]
    process_noise: float  # q, Q = q I [m^2 per step]
    r: np.ndarray  # (4,) R entries 00, 01, 10, 11 [m^2] (N = 2: r[0] the variance, the rest 0)
    r_inv: np.ndarray  # (4,) R^-1 entries as np.linalg.inv gives them (the bound's weight)
    c: float  # propagation speed [m/s]
    sigma_toa: float  # [s]


class GsfFilter(NamedTuple):
    """mixture.GsfParams and what mixture computes from them before any update."""

    grid: np.ndarray  # (C0, 6) the prior's grid (mixture.prior_split): mean x, y, cov 00, 01, 11, log-weight
    split: float  # eta above which a component is split
    merge: float
    turn: float
    reach: float
    log_prune: float  # log(prune), -inf for prune 0: the prune keeps log-weights >= it (or the heaviest)
    log_floor: float  # log(max(prune, 1e-300)): a split's predicted weight against the run's best
    level_div: float  # log(1 / SPLIT_STD^4): mixture._children's level scale
    recheck: int
    max_splits: int
    max_components: int
    offsets: np.ndarray  # (LEVELS, U) split_offsets' offsets per level (padded)
    offset_lw: np.ndarray  # (LEVELS, U) their log-weights
    counts: np.ndarray  # (LEVELS,) int: how many
    shrink: np.ndarray  # (LEVELS,) 1 - beta^2


def _split_tables(split: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """mixture.split_offsets of every level mixture._children can pick (0.5, 1, ..., 12), as it calls it."""
    parts = [
        mixture.split_offsets(mixture.SPLIT_STD ** (-4.0 * lev) * split, split)
        for lev in 0.5 * np.arange(1, LEVELS + 1)
    ]
    width = max(len(u) for u, _, _ in parts)
    offsets, lws = np.zeros((LEVELS, width)), np.zeros((LEVELS, width))
    for i, (u, lw, _) in enumerate(parts):
        offsets[i, : len(u)], lws[i, : len(u)] = u, lw
    counts = np.array([len(u) for u, _, _ in parts], dtype=np.int64)
    shrink = np.array([1.0 - beta * beta for _, _, beta in parts])
    return offsets, lws, counts, shrink


def gsf_inputs(problem, planner: str, criterion: str, tol: float):
    """(GsfFleet, fastloop.ConstraintInputs, GsfLoop, GsfFilter) of a Problem that `supports` covers,
    for planner gradient or search, criterion D, A or E and feasibility tolerance tol [m]; derived
    quantities computed as the numpy path computes them."""
    world, setup = problem.world, problem.estimation
    fl, model, params = world.fleet, world.model, setup.params
    cons = fastloop.constraint_inputs(world.constraints, tol)
    alt = np.asarray(model.altitudes, dtype=float)
    p0 = _f64(setup.prior_cov)
    j0 = inv2(p0)
    r = model.noise_cov()
    r_inv = np.linalg.inv(r)
    grid = mixture.prior_split(setup.prior_mean, setup.prior_cov, params.grid)
    offsets, lws, counts, shrink = _split_tables(params.split)

    def entries(a):
        return _f64(np.pad(a, ((0, 2 - a.shape[0]), (0, 2 - a.shape[1]))).ravel())

    return (
        GsfFleet(
            positions0=_f64(world.positions0),
            headings0=_f64(world.headings0),
            dz2=_f64((alt - model.emitter_altitude) ** 2),
            gap2=_f64((alt[:1] - alt) ** 2),
            step=_f64(fl.step_length),
            max_turn=_f64(fl.max_turn),
            half_arc=_f64(np.minimum(fl.max_turn, np.pi)),
            loiter_radius=_f64(fl.loiter_radius),
            sin_half=_f64(np.sin(fl.loiter_half_turn)),
            cos_half=_f64(np.cos(fl.loiter_half_turn)),
            cos0=_f64(np.cos(world.headings0)),
            sin0=_f64(np.sin(world.headings0)),
            cos_turn=_f64(np.cos(fl.max_turn)),
            sin_turn=_f64(np.sin(fl.max_turn)),
            full_turn=np.ascontiguousarray(np.asarray(fl.max_turn) >= np.pi),
        ),
        cons,
        GsfLoop(
            criterion=fastloop.CRITERION_CODES[criterion],
            planner=PLANNER_CODES[planner],
            arc=_f64(np.linspace(-1.0, 1.0, problem.planner_options.grid)),
            sweeps=int(problem.planner_options.sweeps),
            steps=int(world.steps),
            truth=_f64(world.truth),
            prior_mean=_f64(setup.prior_mean),
            prior_cov=_f64([p0[0, 0], p0[0, 1], p0[1, 1]]),
            prior_info=_f64(j0.ravel()),
            process_noise=float(setup.transition.covar(world.dt)[0, 0]),
            r=entries(r),
            r_inv=entries(r_inv),
            c=float(model.c),
            sigma_toa=float(model.sigma_toa),
        ),
        GsfFilter(
            grid=_f64(
                np.column_stack(
                    [grid.means, grid.covs[:, 0, 0], grid.covs[:, 0, 1], grid.covs[:, 1, 1], grid.log_weights]
                )
            ),
            split=float(params.split),
            merge=float(params.merge),
            turn=float(params.turn),
            reach=float(params.reach),
            log_prune=float(np.log(params.prune)) if params.prune > 0.0 else -math.inf,
            log_floor=float(np.log(max(params.prune, 1e-300))),
            level_div=float(np.log(1.0 / mixture.SPLIT_STD**4)),
            recheck=int(params.recheck),
            max_splits=int(params.max_splits),
            max_components=int(params.max_components),
            offsets=offsets,
            offset_lw=lws,
            counts=counts,
            shrink=shrink,
        ),
    )


# ------------------------------------------------------------------ small closed forms (jitted by _compile)

_GH = float(mixture._GH)
_TWO_PI = 2.0 * math.pi
_INV_TWO_PI = 1.0 / _TWO_PI
# columns of a component row: mean x, y; cov 00, 01, 11; log-weight; h (m <= 2); H rows (m x 2); fresh
_NF = 13


def _wrap(a):
    """linalg.wrap_angle of one angle [rad]."""
    w = a - _TWO_PI * math.floor((a + math.pi) * _INV_TWO_PI)
    if w >= math.pi:
        w -= _TWO_PI
    if w < -math.pi:
        w += _TWO_PI
    return w


def _unit(px, py, sx, sy, dz2):
    """Slant range and horizontal unit line-of-sight vector from (sx, sy) to (px, py) (tdoa.unit_vectors)."""
    dx, dy = px - sx, py - sy
    r = math.sqrt(dx * dx + dy * dy + dz2)
    if r > 0.0:
        return r, dx / r, dy / r
    return r, 0.0, 0.0


def _predict(px, py, sx, sy, dz2, n):
    """h(p) = (r^1 - r^2, r^1 - r^3) at p (the second 0 for N = 2)."""
    r0 = math.sqrt((px - sx[0]) * (px - sx[0]) + (py - sy[0]) * (py - sy[0]) + dz2[0])
    r1 = math.sqrt((px - sx[1]) * (px - sx[1]) + (py - sy[1]) * (py - sy[1]) + dz2[1])
    h1 = 0.0
    if n == 3:
        r2 = math.sqrt((px - sx[2]) * (px - sx[2]) + (py - sy[2]) * (py - sy[2]) + dz2[2])
        h1 = r0 - r2
    return r0 - r1, h1


def _linearize_row(buf, t, sx, sy, dz2, n):
    """h and H at component t's mean into its columns 6..11 (tdoa.TdoaModel.linearize)."""
    mx, my = buf[t, 0], buf[t, 1]
    r0, u0x, u0y = _unit(mx, my, sx[0], sy[0], dz2[0])
    for j in range(1, n):
        rj, ujx, ujy = _unit(mx, my, sx[j], sy[j], dz2[j])
        buf[t, 5 + j] = r0 - rj
        buf[t, 6 + 2 * j] = u0x - ujx
        buf[t, 7 + 2 * j] = u0y - ujy
    if n == 2:  # no second range difference: zeros, so that the sums over it stay finite
        buf[t, 7], buf[t, 10], buf[t, 11] = 0.0, 0.0, 0.0


def _solve2(s00, s01, s10, s11, b0, b1):
    """S^-1 b for a 2x2 S (psd_solve; a closed form here, LAPACK there: the same to rounding)."""
    det = s00 * s11 - s01 * s10
    return (s11 * b0 - s01 * b1) / det, (s00 * b1 - s10 * b0) / det


def _quad2(s00, s01, s10, s11, e0, e1):
    """e^T S^-1 e (gate.normalized_innovation_squared): sum e * solve(S, e)."""
    x0, x1 = _solve2(s00, s01, s10, s11, e0, e1)
    return e0 * x0 + e1 * x1


def _posterior(pa, pb, pd, h00, h01, h10, h11, m, r):
    """P+ of P^- = [[pa, pb], [pb, pd]] after rows H (m = 1: h00, h01; m = 2: both) with noise R r (4,)
    (linalg.posterior_covariance: the 2x1 closed form, or the matmul form symmetrized)."""
    if m == 1:
        return closed_forms.posterior_2x1(pa, pb, pd, h00, h01, r[0])
    hp00, hp01 = h00 * pa + h01 * pb, h00 * pb + h01 * pd  # H P
    hp10, hp11 = h10 * pa + h11 * pb, h10 * pb + h11 * pd
    s00, s01 = hp00 * h00 + hp01 * h01 + r[0], hp00 * h10 + hp01 * h11 + r[1]
    s10, s11 = hp10 * h00 + hp11 * h01 + r[2], hp10 * h10 + hp11 * h11 + r[3]
    x00, x10 = _solve2(s00, s01, s10, s11, hp00, hp10)  # S^-1 H P, column 0
    x01, x11 = _solve2(s00, s01, s10, s11, hp01, hp11)
    c00 = pa - (hp00 * x00 + hp10 * x10)  # P - (H P)^T S^-1 H P
    c01 = pb - (hp00 * x01 + hp10 * x11)
    c10 = pb - (hp01 * x00 + hp11 * x10)
    c11 = pd - (hp01 * x01 + hp11 * x11)
    return c00, 0.5 * (c01 + c10), c11


def _criterion_value(crit, a, b, d):
    """J(P+) of criterion code crit (criteria.d_optimality, a_optimality, e_optimality)."""
    if crit == 0:
        return closed_forms.det2(a, b, b, d)
    if crit == 1:
        return a + d
    return closed_forms.eig2_max_value(a, b, d)[0]


def _eigvecs(p, q, s):
    """Unit eigenvectors of [[p, q], [q, s]], the smallest eigenvalue's first (np.linalg.eigh's order;
    a closed form here, up to sign and rounding: mixture.shape's uses are even in the sign)."""
    lam, half = closed_forms.eig2_max_value(p, q, s)
    if half >= 0:
        v0, v1 = lam - s, q
    else:
        v0, v1 = q, lam - p
    nv = math.sqrt(v0 * v0 + v1 * v1)
    if nv == 0.0:
        v0, v1 = 1.0, 0.0
    else:
        v0, v1 = v0 / nv, v1 / nv
    return -v1, v0, v0, v1  # (smallest's x, y), (largest's x, y)


# ------------------------------------------------------------------ the filter, one run's components


def _test_row(buf, t, z0, z1, sx, sy, dz2, n, m, r):
    """mixture.shape, reach_nis and _split_axis of component t: -> (eta, axis x, y, nis, loglik)."""
    eta, ax, ay, hm0, hm1, s00, s01, s11, logdet = _shape_row(buf, t, sx, sy, dz2, n, m, r)
    nis, loglik = _reach(hm0, hm1, s00, s01, s11, logdet, z0, z1, m)
    return eta, ax, ay, nis, loglik


def _reach(hm0, hm1, s00, s01, s11, logdet, z0, z1, m):
    """mixture.reach_nis: the NIS of z under the unscented S and the predicted log-likelihood."""
    if m == 1:
        nu = z0 - hm0
        nis = nu * (nu / s00)
    else:
        nis = _quad2(s00, s01, s01, s11, z0 - hm0, z1 - hm1)
    return nis, -0.5 * (nis + logdet)


def _shape_row(buf, t, sx, sy, dz2, n, m, r):
    """mixture.shape and _split_axis of component t (what does not depend on z): -> (eta, axis x, y,
    E[h] (2), S_ut entries 00, 01, 11, log det S_ut)."""
    mx, my, a, b, d = buf[t, 0], buf[t, 1], buf[t, 2], buf[t, 3], buf[t, 4]
    l00 = math.sqrt(a)
    l10 = b / l00
    l11 = math.sqrt(max(d - l10 * l10, 0.0))
    if m == 1:  # mixture._shape_one
        h, hx, hy, rr = buf[t, 6], buf[t, 8], buf[t, 9], r[0]
        g0, g1 = hx * l00 + hy * l10, hy * l11
        nn = math.sqrt(g0 * g0 + g1 * g1)
        if nn == 0.0:
            nn = 1.0
        c0, c1 = g0 / nn, g1 / nn
        a00, a10 = l00 * -c1, l10 * -c1 + l11 * c0
        a01, a11 = l00 * c0, l10 * c0 + l11 * c1
        sx0, sx1, sy0, sy1 = _GH * a00, _GH * a01, _GH * a10, _GH * a11
        hp0 = _predict(mx + sx0, my + sy0, sx, sy, dz2, n)[0]
        hp1 = _predict(mx + sx1, my + sy1, sx, sy, dz2, n)[0]
        hp2 = _predict(mx - sx0, my - sy0, sx, sy, dz2, n)[0]
        hp3 = _predict(mx - sx1, my - sy1, sx, sy, dz2, n)[0]
        ls0 = hx * sx0 + hy * sy0  # (eta along v_1 is not needed for one range difference)
        ep0, em0 = hp0 - (h + ls0), hp2 - (h - ls0)
        eta = (ep0 * (ep0 / rr) + em0 * (em0 / rr)) / 6.0
        h_mean = h / 3.0 + (((hp0 + hp1) + hp2) + hp3) / 6.0
        e, e0, e1, e2, e3 = h - h_mean, hp0 - h_mean, hp1 - h_mean, hp2 - h_mean, hp3 - h_mean
        s_ut = (e * e / 3.0 + (((e0 * e0 + e1 * e1) + e2 * e2) + e3 * e3) / 6.0) + rr
        return eta, a00, a10, h_mean, 0.0, s_ut, 0.0, 0.0, math.log(s_ut)
    # two range differences: mixture.shape's general branch
    h0, h1 = buf[t, 6], buf[t, 7]
    j00, j01, j10, j11 = buf[t, 8], buf[t, 9], buf[t, 10], buf[t, 11]
    hl00, hl01 = j00 * l00 + j01 * l10, j01 * l11  # H L
    hl10, hl11 = j10 * l00 + j11 * l10, j11 * l11
    x00, x10 = _solve2(r[0], r[1], r[2], r[3], hl00, hl10)  # R^-1 H L
    x01, x11 = _solve2(r[0], r[1], r[2], r[3], hl01, hl11)
    q00 = hl00 * x00 + hl10 * x10
    q01 = hl00 * x01 + hl10 * x11
    q10 = hl01 * x00 + hl11 * x10
    q11 = hl01 * x01 + hl11 * x11
    v0x, v0y, v1x, v1y = _eigvecs(q00, 0.5 * (q01 + q10), q11)
    st0x, st0y = _GH * (l00 * v0x), _GH * (l10 * v0x + l11 * v0y)  # sqrt 3 L v_j
    st1x, st1y = _GH * (l00 * v1x), _GH * (l10 * v1x + l11 * v1y)
    p00, p01 = _predict(mx + st0x, my + st0y, sx, sy, dz2, n)
    p10, p11 = _predict(mx + st1x, my + st1y, sx, sy, dz2, n)
    p20, p21 = _predict(mx - st0x, my - st0y, sx, sy, dz2, n)
    p30, p31 = _predict(mx - st1x, my - st1y, sx, sy, dz2, n)
    ls00, ls01 = j00 * st0x + j01 * st0y, j10 * st0x + j11 * st0y  # H sqrt 3 L v_0
    ls10, ls11 = j00 * st1x + j01 * st1y, j10 * st1x + j11 * st1y
    q0 = _quad2(r[0], r[1], r[2], r[3], p00 - (h0 + ls00), p01 - (h1 + ls01))
    q1 = _quad2(r[0], r[1], r[2], r[3], p10 - (h0 + ls10), p11 - (h1 + ls11))
    q2 = _quad2(r[0], r[1], r[2], r[3], p20 - (h0 - ls00), p21 - (h1 - ls01))
    q3 = _quad2(r[0], r[1], r[2], r[3], p30 - (h0 - ls10), p31 - (h1 - ls11))
    eta0, eta1 = (q0 + q2) / 6.0, (q1 + q3) / 6.0
    hm0 = h0 / 3.0 + (((p00 + p10) + p20) + p30) / 6.0
    hm1 = h1 / 3.0 + (((p01 + p11) + p21) + p31) / 6.0
    d00, d01 = h0 - hm0, h1 - hm1
    w1 = 1.0 / 6.0
    s00 = (1.0 / 3.0) * d00 * d00
    s01 = (1.0 / 3.0) * d00 * d01
    s11 = (1.0 / 3.0) * d01 * d01
    for pa_, pb_ in ((p00, p01), (p10, p11), (p20, p21), (p30, p31)):
        e0, e1 = pa_ - hm0, pb_ - hm1
        s00 += w1 * e0 * e0
        s01 += w1 * e0 * e1
        s11 += w1 * e1 * e1
    s00, s01, s10, s11 = s00 + r[0], s01 + r[1], s01 + r[2], s11 + r[3]
    logdet = math.log(s00 * s11 - s01 * s10)
    if eta0 >= eta1:
        return eta0, st0x / _GH, st0y / _GH, hm0, hm1, s00, s01, s11, logdet
    return eta1, st1x / _GH, st1y / _GH, hm0, hm1, s00, s01, s11, logdet


def _ekf_row(buf, t, z0, z1, m, r):
    """kalman.ekf_update_linearized of component t at its linearization, in place. -> (log det S,
    nu^T S^-1 nu, S entries 00, 01, 11) for the reweighing."""
    k00, k01, k10, k11, ca, cb, cd, logdet, s00, s01, s11 = _gain_row(buf, t, m, r)
    nu0, nu1 = z0 - buf[t, 6], z1 - buf[t, 7]
    buf[t, 0], buf[t, 1] = _correct(buf[t, 0], buf[t, 1], k00, k01, k10, k11, nu0, nu1, m)
    buf[t, 2], buf[t, 3], buf[t, 4] = ca, cb, cd
    return logdet, _innovation_quad(s00, s01, s11, nu0, nu1, m), s00, s01, s11


def _correct(mx, my, k00, k01, k10, k11, nu0, nu1, m):
    """kalman.ekf_correct: the mean plus K nu."""
    if m == 1:
        return mx + k00 * nu0, my + k10 * nu0
    return mx + (k00 * nu0 + k01 * nu1), my + (k10 * nu0 + k11 * nu1)


def _innovation_quad(s00, s01, s11, nu0, nu1, m):
    """nu^T S^-1 nu (gate.normalized_innovation_squared)."""
    if m == 1:
        return nu0 * (nu0 / s00)
    return _quad2(s00, s01, s01, s11, nu0, nu1)


def _gain_row(buf, t, m, r):
    """kalman.ekf_gain of component t at its linearization (what the update does not take from z):
    -> (K entries 00, 01, 10, 11 (m = 1: K in 00, 10), the Joseph covariance 00, 01, 11,
    log det S, S entries 00, 01, 11)."""
    a, b, d = buf[t, 2], buf[t, 3], buf[t, 4]
    if m == 1:
        h0, h1 = buf[t, 8], buf[t, 9]
        k0, k1, s = closed_forms.gain_2x1(a, b, d, h0, h1, r[0])
        ca, cb, cd = closed_forms.joseph_2x1(a, b, d, k0, k1, h0, h1, r[0])
        return k0, 0.0, k1, 0.0, ca, cb, cd, math.log(s), s, 0.0, 0.0
    j00, j01, j10, j11 = buf[t, 8], buf[t, 9], buf[t, 10], buf[t, 11]
    hp00, hp01 = j00 * a + j01 * b, j00 * b + j01 * d  # H P
    hp10, hp11 = j10 * a + j11 * b, j10 * b + j11 * d
    s00, s01 = hp00 * j00 + hp01 * j01 + r[0], hp00 * j10 + hp01 * j11 + r[1]
    s10, s11 = hp10 * j00 + hp11 * j01 + r[2], hp10 * j10 + hp11 * j11 + r[3]
    x00, x10 = _solve2(s00, s01, s10, s11, hp00, hp10)  # S^-1 H P; K = its transpose
    x01, x11 = _solve2(s00, s01, s10, s11, hp01, hp11)
    k00, k01, k10, k11 = x00, x10, x01, x11
    a00, a01 = 1.0 - (k00 * j00 + k01 * j10), -(k00 * j01 + k01 * j11)  # I - K H
    a10, a11 = -(k10 * j00 + k11 * j10), 1.0 - (k10 * j01 + k11 * j11)
    ap00, ap01 = a00 * a + a01 * b, a00 * b + a01 * d
    ap10, ap11 = a10 * a + a11 * b, a10 * b + a11 * d
    kr00, kr01 = k00 * r[0] + k01 * r[2], k00 * r[1] + k01 * r[3]
    kr10, kr11 = k10 * r[0] + k11 * r[2], k10 * r[1] + k11 * r[3]
    m00 = (ap00 * a00 + ap01 * a01) + (kr00 * k00 + kr01 * k01)
    m01 = (ap00 * a10 + ap01 * a11) + (kr00 * k10 + kr01 * k11)
    m10 = (ap10 * a00 + ap11 * a01) + (kr10 * k00 + kr11 * k01)
    m11 = (ap10 * a10 + ap11 * a11) + (kr10 * k10 + kr11 * k11)
    return k00, k01, k10, k11, m00, 0.5 * (m01 + m10), m11, math.log(s00 * s11 - s01 * s10), s00, s01, s11


def _moments(buf, nc):
    """mixture.flat_moments of the first nc rows: mean x, y and covariance 00, 01, 11."""
    ex, ey = 0.0, 0.0
    for t in range(nc):
        w = math.exp(buf[t, 5])
        ex += w * buf[t, 0]
        ey += w * buf[t, 1]
    ca, cb, cd = 0.0, 0.0, 0.0
    for t in range(nc):
        w = math.exp(buf[t, 5])
        d0, d1 = buf[t, 0] - ex, buf[t, 1] - ey
        ca += w * (buf[t, 2] + d0 * d0)
        cb += w * (buf[t, 3] + d0 * d1)
        cd += w * (buf[t, 4] + d1 * d1)
    return ex, ey, ca, cb, cd


def _collapse(buf, nc, sx, sy, dz2, n, m, r, merge, turn):
    """mixture.collapse of one run (nc > 1 rows, linearized): True if its mixture became one Gaussian
    (row 0: the moments, linearized at the mean)."""
    ex, ey, ca, cb, cd = _moments(buf, nc)
    l00 = math.sqrt(ca)
    l10 = cb / l00
    l11 = math.sqrt(max(cd - l10 * l10, 0.0))
    r0, u0x, u0y = _unit(ex, ey, sx[0], sy[0], dz2[0])
    ah0, ah1, aj00, aj01, aj10, aj11 = 0.0, 0.0, 0.0, 0.0, 0.0, 0.0
    for j in range(1, n):
        rj, ujx, ujy = _unit(ex, ey, sx[j], sy[j], dz2[j])
        if j == 1:
            ah0, aj00, aj01 = r0 - rj, u0x - ujx, u0y - ujy
        else:
            ah1, aj10, aj11 = r0 - rj, u0x - ujx, u0y - ujy
    dev_sum, jvar_sum = 0.0, 0.0
    if m == 1:
        g0, g1 = aj00 * l00 + aj01 * l10, aj01 * l11
        gg = max(g0 * g0 + g1 * g1, 1e-300)
        for t in range(nc):
            w = math.exp(buf[t, 5])
            dm0, dm1 = buf[t, 0] - ex, buf[t, 1] - ey
            dd = buf[t, 6] - (ah0 + (aj00 * dm0 + aj01 * dm1))
            ex_, ey_ = buf[t, 8] - aj00, buf[t, 9] - aj01
            e0, e1 = ex_ * l00 + ey_ * l10, ey_ * l11
            dev_sum += w * (dd * (dd / r[0]))
            jvar_sum += w * ((e0 * e0 + e1 * e1) / gg)
    else:
        hl00, hl01 = aj00 * l00 + aj01 * l10, aj01 * l11
        hl10, hl11 = aj10 * l00 + aj11 * l10, aj11 * l11
        gg = max(((hl00 * hl00 + hl01 * hl01) + hl10 * hl10) + hl11 * hl11, 1e-300)
        for t in range(nc):
            w = math.exp(buf[t, 5])
            dm0, dm1 = buf[t, 0] - ex, buf[t, 1] - ey
            d0 = buf[t, 6] - (ah0 + (aj00 * dm0 + aj01 * dm1))
            d1 = buf[t, 7] - (ah1 + (aj10 * dm0 + aj11 * dm1))
            q00, q01 = buf[t, 8] - aj00, buf[t, 9] - aj01
            q10, q11 = buf[t, 10] - aj10, buf[t, 11] - aj11
            e00, e01 = q00 * l00 + q01 * l10, q01 * l11
            e10, e11 = q10 * l00 + q11 * l10, q11 * l11
            dev_sum += w * _quad2(r[0], r[1], r[2], r[3], d0, d1)
            jvar_sum += w * ((((e00 * e00 + e01 * e01) + e10 * e10) + e11 * e11) / gg)
    if not (dev_sum < merge and jvar_sum < turn):
        return False
    buf[0, 0], buf[0, 1], buf[0, 2], buf[0, 3], buf[0, 4], buf[0, 5] = ex, ey, ca, cb, cd, 0.0
    buf[0, 6], buf[0, 7], buf[0, 8], buf[0, 9], buf[0, 10], buf[0, 11] = ah0, ah1, aj00, aj01, aj10, aj11
    return True


def _grown(buf, nc, need):
    """buf, or a copy with room for `need` rows (its first nc rows kept)."""
    if buf.shape[0] >= need:
        return buf
    out = np.empty((max(need, 2 * buf.shape[0]), buf.shape[1]))
    out[:nc] = buf[:nc]
    return out


def _split(buf, nxt, scr, nc, z0, z1, sx, sy, dz2, n, m, r, gf):
    """mixture.split of one run whose rows are all to be tested (check). -> (buf, nxt, scr, nc)."""
    for t in range(nc):
        buf[t, 12] = 1.0
    best = -math.inf
    for _ in range(gf.max_splits):
        tested = False
        for t in range(nc):
            if buf[t, 12] != 0.0:
                tested = True
                eta, ax, ay, nis, loglik = _test_row(buf, t, z0, z1, sx, sy, dz2, n, m, r)
                pred = buf[t, 5] + loglik
                scr[t, 0], scr[t, 1], scr[t, 2], scr[t, 3], scr[t, 4] = eta, ax, ay, nis, pred
                best = max(best, pred)
        if not tested:
            break
        room = nc <= gf.max_components
        bad, born = 0, 0
        for t in range(nc):
            scr[t, 5] = -1.0
            if buf[t, 12] != 0.0 and room:
                eta = scr[t, 0]
                if eta > gf.split and scr[t, 3] <= gf.reach and scr[t, 4] >= best + gf.log_floor:
                    level = math.ceil(math.log(eta / gf.split) / gf.level_div * 2.0) / 2.0
                    lev = int(min(level, 12.0) * 2.0) - 1
                    scr[t, 5] = lev
                    born += gf.counts[lev]
                    scr[bad, 6] = t  # the parents, in order
                    bad += 1
        if bad == 0:
            break
        nxt = _grown(nxt, 0, nc - bad + born)
        out = 0
        for t in range(nc):  # the components kept, in order, then the children (mixture.split's sort)
            if scr[t, 5] < 0.0:
                nxt[out, :12] = buf[t, :12]
                nxt[out, 12] = 0.0
                out += 1
        for lev in range(LEVELS):  # by size, then parent, then child (mixture._children)
            shrink = gf.shrink[lev]
            for p in range(bad):
                t = int(scr[p, 6])
                if scr[t, 5] != lev:
                    continue
                wx, wy = scr[t, 1], scr[t, 2]
                ca = buf[t, 2] - shrink * (wx * wx)
                cb = buf[t, 3] - shrink * (wx * wy)
                cd = buf[t, 4] - shrink * (wy * wy)
                for i in range(gf.counts[lev]):
                    u = gf.offsets[lev, i]
                    nxt[out, 0], nxt[out, 1] = buf[t, 0] + u * wx, buf[t, 1] + u * wy
                    nxt[out, 2], nxt[out, 3], nxt[out, 4] = ca, cb, cd
                    nxt[out, 5] = buf[t, 5] + gf.offset_lw[lev, i]
                    nxt[out, 12] = 1.0
                    _linearize_row(nxt, out, sx, sy, dz2, n)
                    out += 1
        buf, nxt, nc = nxt, buf, out
        scr = _grown(scr, 0, nc)
    return buf, nxt, scr, nc


def _update(buf, nxt, scr, nc, updates, z0, z1, sx, sy, dz2, n, m, r, gf):
    """mixture.gsf_update of one run (its rows the predicted components). -> (buf, nxt, scr, nc,
    the moments ex, ey, ca, cb, cd, the NIS of the mixture's innovation)."""
    due = updates % gf.recheck == 0
    _linearize_row(buf, 0, sx, sy, dz2, n)
    if nc == 1 and not due:  # the EKF (the mixture code gives the same bits: weight 1, log-weight 0)
        _, _, s00, s01, s11 = _ekf_row(buf, 0, z0, z1, m, r)
        nu0, nu1 = z0 - buf[0, 6], z1 - buf[0, 7]
        nis = nu0 * (nu0 / s00) if m == 1 else _quad2(s00, s01, s01, s11, nu0, nu1)
        return buf, nxt, scr, nc, buf[0, 0], buf[0, 1], buf[0, 2], buf[0, 3], buf[0, 4], nis
    for t in range(1, nc):
        _linearize_row(buf, t, sx, sy, dz2, n)
    if nc > 1 and _collapse(buf, nc, sx, sy, dz2, n, m, r, gf.merge, gf.turn):
        nc = 1
    if nc > 1 or due:
        buf, nxt, scr, nc = _split(buf, nxt, scr, nc, z0, z1, sx, sy, dz2, n, m, r, gf)
    # update and reweigh (mixture.update_components, reweigh): the innovation's moments with the old weights
    zh0, zh1 = 0.0, 0.0
    for t in range(nc):
        w = math.exp(buf[t, 5])
        zh0 += w * buf[t, 6]
        zh1 += w * buf[t, 7]
    sm00, sm01, sm11 = 0.0, 0.0, 0.0
    top = -math.inf
    for t in range(nc):
        w = math.exp(buf[t, 5])
        dz0, dz1 = buf[t, 6] - zh0, buf[t, 7] - zh1
        logdet, quad, s00, s01, s11 = _ekf_row(buf, t, z0, z1, m, r)
        sm00 += w * (s00 + dz0 * dz0)
        sm01 += w * (s01 + dz0 * dz1)
        sm11 += w * (s11 + dz1 * dz1)
        buf[t, 5] = buf[t, 5] - 0.5 * (quad + logdet)
        top = max(top, buf[t, 5])
    nc = _prune(buf, nc, top, gf.log_prune)
    ex, ey, ca, cb, cd = _moments(buf, nc)
    nu0, nu1 = z0 - zh0, z1 - zh1
    if m == 1:
        nis = nu0 * (nu0 / sm00)
    else:
        nis = _quad2(sm00, sm01, sm01, sm11, nu0, nu1)
    return buf, nxt, scr, nc, ex, ey, ca, cb, cd, nis


def _one_splits(buf, z0, z1, sx, sy, dz2, n, m, r, max_splits, split, reach, log_floor):
    """Would mixture.split split the run's one Gaussian (row 0, linearized here)? Its first round:
    predicted log-weight 0 + loglik, the run's best (mixture._splits_now); the filter's parameters of
    those names."""
    _linearize_row(buf, 0, sx, sy, dz2, n)
    eta, _, _, nis, loglik = _test_row(buf, 0, z0, z1, sx, sy, dz2, n, m, r)
    pred = buf[0, 5] + loglik
    return max_splits > 0 and eta > split and nis <= reach and pred >= pred + log_floor


def _prune(buf, nc, top, log_prune):
    """mixture.reweigh's end on rows updated and reweighed (top: their largest log-weight):
    run_log_normalize, the prune, normalized again (one Gaussian's log-weight becomes 0 exactly). -> nc."""
    if nc > 1:
        tot = 0.0
        for t in range(nc):
            tot += math.exp(buf[t, 5] - top)
        shift = top + math.log(tot)
        top2 = -math.inf
        for t in range(nc):
            buf[t, 5] = buf[t, 5] - shift
            top2 = max(top2, buf[t, 5])
        out = 0
        for t in range(nc):
            # (a log-weight of -inf is an empty slot to mixture.flatten: gone at the next update)
            if buf[t, 5] != -math.inf and (buf[t, 5] >= log_prune or buf[t, 5] == top2):
                if out != t:
                    buf[out, :12] = buf[t, :12]
                out += 1
        nc = out
        top = -math.inf
        for t in range(nc):
            top = max(top, buf[t, 5])
    tot = 0.0
    for t in range(nc):
        tot += math.exp(buf[t, 5] - top)
    shift = top + math.log(tot)
    for t in range(nc):
        buf[t, 5] = buf[t, 5] - shift
    return nc


# ------------------------------------------------------------------ the first update, shared by the runs
# At step 1 every run of a batch holds the prior's grid with the UAVs at the same waypoints (nothing
# random has happened yet): only z differs, so what the split tests and the EKF take from a component
# alone is computed once per component for all runs, as mixture.split_shared and update_shared do.
# A node is a component with those results; a run holds some of them (in split's order).

_NODE = 37  # columns: a component row (0..12), then shape, children and gain (_NODE_* below)
_N_ETA, _N_AX, _N_AY, _N_HM0, _N_HM1, _N_SU00, _N_SU01, _N_SU11, _N_LDU = 13, 14, 15, 16, 17, 18, 19, 20, 21
_N_CHILD, _N_NCHILD = 22, 23  # first child's row and count (count -1: not made yet)
_N_K = 24  # K entries 00, 01, 10, 11 (24..27), the Joseph covariance (28..30), log det S (31), S (32..34)


def _node_fill(nodes, t, sx, sy, dz2, n, m, r):
    """Node t's linearization, shape and gain from its component row."""
    _linearize_row(nodes, t, sx, sy, dz2, n)
    eta, ax, ay, hm0, hm1, s00, s01, s11, logdet = _shape_row(nodes, t, sx, sy, dz2, n, m, r)
    nodes[t, _N_ETA], nodes[t, _N_AX], nodes[t, _N_AY] = eta, ax, ay
    nodes[t, _N_HM0], nodes[t, _N_HM1], nodes[t, _N_SU00], nodes[t, _N_SU01] = hm0, hm1, s00, s01
    nodes[t, _N_SU11], nodes[t, _N_LDU] = s11, logdet
    nodes[t, _N_NCHILD] = -1.0
    k00, k01, k10, k11, ca, cb, cd, ld, q00, q01, q11 = _gain_row(nodes, t, m, r)
    nodes[t, 24], nodes[t, 25], nodes[t, 26], nodes[t, 27] = k00, k01, k10, k11
    nodes[t, 28], nodes[t, 29], nodes[t, 30], nodes[t, 31] = ca, cb, cd, ld
    nodes[t, 32], nodes[t, 33], nodes[t, 34] = q00, q01, q11


def _first_nodes(nodes, nn, held_ptr, held, z, sx, sy, dz2, n, m, r, gf):
    """mixture.split_shared for the runs' first measurements z (M, 2) on nodes[:nn] (the predicted
    grid, filled): each run's components after the split, as node rows, into held[held_ptr[i]:
    held_ptr[i + 1]]. A run's list is split's order: the components kept, then the last round's
    children, which are the ones still to test (cur[f0:nc]). -> (nodes, nn, held)."""
    runs = z.shape[0]
    cur = np.empty(4 * nn, dtype=np.int64)
    pred, lev = np.empty(4 * nn), np.empty(4 * nn, dtype=np.int64)
    par_node, par_lev = np.empty(4 * nn, dtype=np.int64), np.empty(4 * nn, dtype=np.int64)
    c0 = nn
    for i in range(runs):
        z0, z1 = z[i, 0], z[i, 1]
        nc, f0 = c0, 0
        for t in range(nc):
            cur[t] = t
        best = -math.inf
        for _ in range(gf.max_splits):
            if f0 == nc:
                break
            for t in range(f0, nc):
                v = cur[t]
                nis, loglik = _reach(
                    nodes[v, _N_HM0],
                    nodes[v, _N_HM1],
                    nodes[v, _N_SU00],
                    nodes[v, _N_SU01],
                    nodes[v, _N_SU11],
                    nodes[v, _N_LDU],
                    z0,
                    z1,
                    m,
                )
                pred[t] = nodes[v, 5] + loglik
                best = max(best, pred[t])
                lev[t] = 0 if nis <= gf.reach else -1  # (0: to decide below)
            room = nc <= gf.max_components
            bad, born = 0, 0
            for t in range(f0, nc):
                v = cur[t]
                eta = nodes[v, _N_ETA]
                if room and lev[t] == 0 and eta > gf.split and pred[t] >= best + gf.log_floor:
                    level = math.ceil(math.log(eta / gf.split) / gf.level_div * 2.0) / 2.0
                    lev[t] = int(min(level, 12.0) * 2.0) - 1
                    par_node[bad], par_lev[bad] = v, lev[t]
                    bad += 1
                    born += gf.counts[lev[t]]
                else:
                    lev[t] = -1
            if bad == 0:
                break
            out = f0
            for t in range(f0, nc):  # the tested ones kept, in order, after those kept before
                if lev[t] < 0:
                    cur[out] = cur[t]
                    out += 1
            f0 = out
            need = out + born
            if cur.shape[0] < need:
                grown_cur = np.empty(2 * need, dtype=np.int64)
                grown_cur[:out] = cur[:out]
                cur = grown_cur
                pred, lev = np.empty(2 * need), np.empty(2 * need, dtype=np.int64)  # (read again next round)
                grown_node, grown_lev = np.empty(2 * need, dtype=np.int64), np.empty(2 * need, dtype=np.int64)
                grown_node[:bad], grown_lev[:bad] = par_node[:bad], par_lev[:bad]
                par_node, par_lev = grown_node, grown_lev
            for level_i in range(LEVELS):  # then the children: by size, then parent, then child
                for p in range(bad):
                    if par_lev[p] != level_i:
                        continue
                    v = par_node[p]
                    if nodes[v, _N_NCHILD] < 0.0:  # its children, made once
                        cnt = gf.counts[level_i]
                        nodes = _grown(nodes, nn, nn + cnt)
                        shrink = gf.shrink[level_i]
                        wx, wy = nodes[v, _N_AX], nodes[v, _N_AY]
                        ca = nodes[v, 2] - shrink * (wx * wx)
                        cb = nodes[v, 3] - shrink * (wx * wy)
                        cd = nodes[v, 4] - shrink * (wy * wy)
                        for c in range(cnt):
                            u = gf.offsets[level_i, c]
                            nodes[nn + c, 0], nodes[nn + c, 1] = nodes[v, 0] + u * wx, nodes[v, 1] + u * wy
                            nodes[nn + c, 2], nodes[nn + c, 3], nodes[nn + c, 4] = ca, cb, cd
                            nodes[nn + c, 5] = nodes[v, 5] + gf.offset_lw[level_i, c]
                            _node_fill(nodes, nn + c, sx, sy, dz2, n, m, r)
                        nodes[v, _N_CHILD], nodes[v, _N_NCHILD] = nn, cnt
                        nn += cnt
                    first = int(nodes[v, _N_CHILD])
                    for c in range(int(nodes[v, _N_NCHILD])):
                        cur[out] = first + c
                        out += 1
            nc = out
        start = held_ptr[i]
        if held.shape[0] < start + nc:
            grown = np.empty(max(2 * held.shape[0], start + nc), dtype=np.int64)
            grown[:start] = held[:start]
            held = grown
        for t in range(nc):
            held[start + t] = cur[t]
        held_ptr[i + 1] = start + nc
    return nodes, nn, held


def _first_update(buf, nodes, ids, z0, z1, m, log_prune):
    """update_shared of one run holding the nodes ids: its components after the update and the prune
    into buf. -> (nc, the moments ex, ey, ca, cb, cd, the NIS of the mixture's innovation)."""
    nc = ids.shape[0]
    zh0, zh1 = 0.0, 0.0
    for t in range(nc):
        w = math.exp(nodes[ids[t], 5])
        zh0 += w * nodes[ids[t], 6]
        zh1 += w * nodes[ids[t], 7]
    sm00, sm01, sm11 = 0.0, 0.0, 0.0
    top = -math.inf
    for t in range(nc):
        v = ids[t]
        w = math.exp(nodes[v, 5])
        dz0, dz1 = nodes[v, 6] - zh0, nodes[v, 7] - zh1
        s00, s01, s11 = nodes[v, 32], nodes[v, 33], nodes[v, 34]
        sm00 += w * (s00 + dz0 * dz0)
        sm01 += w * (s01 + dz0 * dz1)
        sm11 += w * (s11 + dz1 * dz1)
        nu0, nu1 = z0 - nodes[v, 6], z1 - nodes[v, 7]
        buf[t, 0], buf[t, 1] = _correct(
            nodes[v, 0], nodes[v, 1], nodes[v, 24], nodes[v, 25], nodes[v, 26], nodes[v, 27], nu0, nu1, m
        )
        buf[t, 2], buf[t, 3], buf[t, 4] = nodes[v, 28], nodes[v, 29], nodes[v, 30]
        buf[t, 5] = nodes[v, 5] - 0.5 * (_innovation_quad(s00, s01, s11, nu0, nu1, m) + nodes[v, 31])
        top = max(top, buf[t, 5])
    nc = _prune(buf, nc, top, log_prune)
    ex, ey, ca, cb, cd = _moments(buf, nc)
    nis = _innovation_quad(sm00, sm01, sm11, z0 - zh0, z1 - zh1, m)
    return nc, ex, ey, ca, cb, cd, nis


# ------------------------------------------------------------------ the planners and the steering


def _margins_ok(
    wx, wy, ct, st, ex, ey, rad, sin_d, cos_d, standoff, nf_c, nf_r, area, min_sep, max_sep, tol, zones, pairs, n
):
    """motion._all_margins of the waypoints (wx, wy) flown at headings (ct, st): all >= -tol? (The
    fleet's loiter_radius, sin_half, cos_half and the constraints' fields one by one: see _run_one.)"""
    for i in range(n):
        if zones:
            mz = _zone_margin(
                wx[i], wy[i], ct[i], st[i], rad[i], sin_d[i], cos_d[i], ex, ey, standoff, nf_c, nf_r, area
            )
            if not (mz >= -tol):
                return False
        if pairs:  # each pair once: UAV i's margin is its smallest over the others
            for j in range(i + 1, n):
                pm = _pair_margin(wx[i], wy[i], wx[j], wy[j], min_sep, max_sep)
                if not (pm >= -tol):
                    return False
    return True


def _waypoint_margin(px, py, heading, i, ox, oy, skip, ex, ey, fl, cons, zones, pairs, n):
    """motion.waypoint_margin of UAV i at (px, py) flown at `heading`, against the others' waypoints
    (ox, oy) (UAV `skip` = i left out)."""
    m = math.inf
    if zones:
        m = _zone_margin(
            px,
            py,
            math.cos(heading),
            math.sin(heading),
            fl.loiter_radius[i],
            fl.sin_half[i],
            fl.cos_half[i],
            ex,
            ey,
            cons.standoff,
            cons.no_fly_centers,
            cons.no_fly_radii,
            cons.area,
        )
    if pairs:
        pm = math.inf
        for j in range(n):
            if j != skip:
                pm = min(pm, _pair_margin(px, py, ox[j], oy[j], cons.min_separation, cons.max_separation))
        m = min(m, pm)
    return m


def _gradient(
    crit, ex, ey, pa, pb, pd, sx, sy, ch, sh, cos_turn, sin_turn, full_turn, dz2, n, m, r, ct, st, ux, uy, rr
):
    """planners.gradient and the clamp to the turn arcs: the headings (ct, st) flown from the current
    ones (ch, sh) towards -dJ/ds^i at s_{k-1}, H at the estimate (cos and sin of each); cos_turn,
    sin_turn, full_turn the fleet's."""
    for i in range(n):
        rr[i], ux[i], uy[i] = _unit(ex, ey, sx[i], sy[i], dz2[i])
    h00, h01 = ux[0] - ux[1], uy[0] - uy[1]
    h10, h11 = 0.0, 0.0
    if n == 3:
        h10, h11 = ux[0] - ux[2], uy[0] - uy[2]
    a, b, d = _posterior(pa, pb, pd, h00, h01, h10, h11, m, r)
    d00, d01, d11 = fastloop._criterion_gradient(crit, a, b, d)
    w00, w01, w11 = closed_forms.sandwich2(a, b, d, d00, d01, d11)
    hw00, hw01 = closed_forms.sym_matvec2(w00, w01, w11, h00, h01)
    if m == 1:
        bw00, bw01, bw10, bw11 = hw00 / r[0], hw01 / r[0], 0.0, 0.0
    else:
        hw10, hw11 = closed_forms.sym_matvec2(w00, w01, w11, h10, h11)
        bw00, bw10 = _solve2(r[0], r[1], r[2], r[3], hw00, hw10)
        bw01, bw11 = _solve2(r[0], r[1], r[2], r[3], hw01, hw11)
    g00, g01, g10, g11 = -2.0 * bw00, -2.0 * bw01, -2.0 * bw10, -2.0 * bw11  # dJ/dH
    for i in range(n):
        if i == 0:
            cx, cy = -(g00 + g10), -(g01 + g11)
            if m == 1:
                cx, cy = -g00, -g01
        elif i == 1:
            cx, cy = g00, g01
        else:
            cx, cy = g10, g11
        rng = rr[i] if rr[i] > 0.0 else math.inf
        gx, gy = closed_forms.los_projection(ux[i], uy[i], rng, cx, cy)
        if (gx != 0.0 or gy != 0.0) and math.isfinite(gx) and math.isfinite(gy):
            # motion.clamp_heading on unit vectors, as fastloop's kernel: -g/|g| if within the turn arc
            # of the current heading, else that heading turned by +-omega_max T towards it (no atan2,
            # wrap, cos, sin: the same headings to rounding)
            gn = math.hypot(gx, gy)
            dx, dy = -gx / gn, -gy / gn
            if full_turn[i] or ch[i] * dx + sh[i] * dy >= cos_turn[i]:
                ct[i], st[i] = dx, dy
            else:
                side = 1.0 if ch[i] * dy - sh[i] * dx > 0.0 else -1.0  # exactly behind: right, as wrap(pi) = -pi
                tx = ch[i] * cos_turn[i] - side * sh[i] * sin_turn[i]
                ty = sh[i] * cos_turn[i] + side * ch[i] * sin_turn[i]
                tn = math.hypot(tx, ty)  # keeps |(cos, sin)| = 1 over many turning steps
                ct[i], st[i] = tx / tn, ty / tn
        else:  # the UAV keeps its heading
            ct[i], st[i] = ch[i], sh[i]


def _search(lp, fl, cons, zones, pairs, ex, ey, pa, pb, pd, sx, sy, psi, n, m, r, desired, gx, gy, gh, zm, ox, oy):
    """planners.search_headings: the grid optimum over the turn arcs into `desired`; False where numpy's
    steer would decide (no feasible candidate)."""
    crit, arc, tol, dz2 = lp.criterion, lp.arc, cons.tol, fl.dz2
    g = arc.shape[0]
    for i in range(n):
        for j in range(g):
            gh[i, j] = psi[i] + arc[j] * fl.half_arc[i]
            gx[i, j] = sx[i] + fl.step[i] * math.cos(gh[i, j])
            gy[i, j] = sy[i] + fl.step[i] * math.sin(gh[i, j])
    if n == 2:
        for i in range(2):
            for j in range(g):
                zm[i, j] = math.inf
                if zones:
                    zm[i, j] = _zone_margin(
                        gx[i, j],
                        gy[i, j],
                        math.cos(gh[i, j]),
                        math.sin(gh[i, j]),
                        fl.loiter_radius[i],
                        fl.sin_half[i],
                        fl.cos_half[i],
                        ex,
                        ey,
                        cons.standoff,
                        cons.no_fly_centers,
                        cons.no_fly_radii,
                        cons.area,
                    )
        # the unit vectors at the estimate once per UAV and candidate (TdoaModel.pair_jacobians)
        for j in range(g):
            _, ox[j], oy[j] = _unit(ex, ey, gx[1, j], gy[1, j], dz2[1])
        best, b1, b2 = math.inf, 0, 0
        found = False
        for j1 in range(g):
            _, u0x, u0y = _unit(ex, ey, gx[0, j1], gy[0, j1], dz2[0])
            for j2 in range(g):
                mg = min(zm[0, j1], zm[1, j2])
                if pairs:
                    mg = min(
                        mg,
                        _pair_margin(
                            gx[0, j1], gy[0, j1], gx[1, j2], gy[1, j2], cons.min_separation, cons.max_separation
                        ),
                    )
                if not (mg >= -tol):
                    continue
                a, b, d = closed_forms.posterior_2x1(pa, pb, pd, u0x - ox[j2], u0y - oy[j2], r[0])
                v = _criterion_value(crit, a, b, d)
                if _first_below(v, best, found):
                    best, b1, b2, found = v, j1, j2, True
        if not found:
            return False
        desired[0], desired[1] = _wrap(gh[0, b1]), _wrap(gh[1, b2])
        return True
    # N = 3: coordinate-wise (search_headings' sweeps)
    cx, cy = np.empty(3), np.empty(3)
    for i in range(3):
        desired[i] = psi[i]
    for _ in range(lp.sweeps):
        for i in range(3):
            for q in range(3):
                cx[q] = sx[q] + fl.step[q] * math.cos(desired[q])
                cy[q] = sy[q] + fl.step[q] * math.sin(desired[q])
            best, pick, found = math.inf, 0, False
            best_m, pick_m = -math.inf, 0
            for j in range(g):
                cx[i], cy[i] = gx[i, j], gy[i, j]
                v = _value3(crit, ex, ey, pa, pb, pd, cx, cy, dz2, r)
                mg = _waypoint_margin(gx[i, j], gy[i, j], gh[i, j], i, cx, cy, i, ex, ey, fl, cons, zones, pairs, 3)
                if _first_below(-mg, -best_m, j > 0):
                    best_m, pick_m = mg, j
                if mg >= -tol and _first_below(v, best, found):
                    best, pick, found = v, j, True
            desired[i] = gh[i, pick] if found else gh[i, pick_m]
    for q in range(3):
        cx[q] = sx[q] + fl.step[q] * math.cos(desired[q])
        cy[q] = sy[q] + fl.step[q] * math.sin(desired[q])
    for i in range(3):
        mg = _waypoint_margin(cx[i], cy[i], desired[i], i, cx, cy, i, ex, ey, fl, cons, zones, pairs, 3)
        if not (mg >= -tol):
            return False
    for i in range(3):
        desired[i] = _wrap(desired[i])
    return True


def _first_below(v, best, found):
    """Does v replace best in np.argmin's scan (the first minimum, or the first NaN)?"""
    if not found:
        return True
    if math.isnan(best):
        return False
    return math.isnan(v) or v < best


def _value3(crit, ex, ey, pa, pb, pd, cx, cy, dz2, r):
    """criteria.criterion_value for three UAVs at (cx, cy), H at the estimate."""
    _, u0x, u0y = _unit(ex, ey, cx[0], cy[0], dz2[0])
    _, u1x, u1y = _unit(ex, ey, cx[1], cy[1], dz2[1])
    _, u2x, u2y = _unit(ex, ey, cx[2], cy[2], dz2[2])
    a, b, d = _posterior(pa, pb, pd, u0x - u1x, u0y - u1y, u0x - u2x, u0y - u2y, 2, r)
    return _criterion_value(crit, a, b, d)


# ------------------------------------------------------------------ one run


def _run_one(mrun, fl, cons, lp, gf, noise, values, failed, shared, nodes, held_ptr, held):
    """Run mrun of the draws noise (M, K, N); its metrics into values[:, :, mrun] (4, K+1), or
    failed[mrun] = True if handed back. With `shared`, its first update is the one _first_nodes
    prepared (nodes, and its node rows held[held_ptr[mrun]:held_ptr[mrun + 1]])."""
    # Per-run copies of every array the helpers take: each call counts references to the arrays it is
    # passed, and on arrays shared by all threads those counts contend (it cost more than the arithmetic).
    fl = GsfFleet(
        fl.positions0.copy(),
        fl.headings0.copy(),
        fl.dz2.copy(),
        fl.gap2.copy(),
        fl.step.copy(),
        fl.max_turn.copy(),
        fl.half_arc.copy(),
        fl.loiter_radius.copy(),
        fl.sin_half.copy(),
        fl.cos_half.copy(),
        fl.cos0.copy(),
        fl.sin0.copy(),
        fl.cos_turn.copy(),
        fl.sin_turn.copy(),
        fl.full_turn.copy(),
    )
    cons = fastloop.ConstraintInputs(
        cons.standoff,
        cons.min_separation,
        cons.max_separation,
        cons.no_fly_centers.copy(),
        cons.no_fly_radii.copy(),
        cons.area.copy(),
        cons.tol,
    )
    gf = GsfFilter(
        gf.grid.copy(),
        gf.split,
        gf.merge,
        gf.turn,
        gf.reach,
        gf.log_prune,
        gf.log_floor,
        gf.level_div,
        gf.recheck,
        gf.max_splits,
        gf.max_components,
        gf.offsets.copy(),
        gf.offset_lw.copy(),
        gf.counts.copy(),
        gf.shrink.copy(),
    )
    lp = GsfLoop(
        lp.criterion,
        lp.planner,
        lp.arc.copy(),
        lp.sweeps,
        lp.steps,
        lp.truth.copy(),
        lp.prior_mean.copy(),
        lp.prior_cov.copy(),
        lp.prior_info.copy(),
        lp.process_noise,
        lp.r.copy(),
        lp.r_inv.copy(),
        lp.c,
        lp.sigma_toa,
    )
    n = fl.positions0.shape[0]
    m = n - 1
    g = lp.arc.shape[0]
    r, r_inv, dz2, q = lp.r, lp.r_inv, fl.dz2, lp.process_noise
    zones = fastloop._has_zones(cons.standoff, cons.no_fly_radii, cons.area)
    pairs = cons.min_separation != -math.inf or cons.max_separation != math.inf
    noise_m, local = noise[mrun], values[:, :, mrun]
    sx, sy, psi = np.empty(n), np.empty(n), np.empty(n)
    ch, sh = np.empty(n), np.empty(n)  # cos and sin of the headings
    ux, uy, rr, desired = np.empty(n), np.empty(n), np.empty(n), np.empty(n)
    w = max(g, n)  # the planner's scratch
    pux, puy, prr, pct, pst = np.empty(w), np.empty(w), np.empty(w), np.empty(w), np.empty(w)
    pwx, pwy, ptarget, pox, poy = np.empty(w), np.empty(w), np.empty(w), np.empty(w), np.empty(w)
    gx, gy, gh, zm = np.empty((n, g)), np.empty((n, g)), np.empty((n, g)), np.empty((n, g))
    c0 = gf.grid.shape[0]
    buf = np.empty((max(4 * c0, 64), _NF))
    nxt = np.empty_like(buf)
    scr = np.empty((buf.shape[0], 7))
    for t in range(c0):
        buf[t, :6] = gf.grid[t]
    nc = c0  # the updates so far are k - 1 (no restarts)
    tx, ty = lp.truth[0], lp.truth[1]
    ex, ey = lp.prior_mean[0], lp.prior_mean[1]
    ca, cb, cd = lp.prior_cov[0], lp.prior_cov[1], lp.prior_cov[2]
    j00, j01, j10, j11 = lp.prior_info[0], lp.prior_info[1], lp.prior_info[2], lp.prior_info[3]
    for i in range(n):
        sx[i], sy[i], psi[i] = fl.positions0[i, 0], fl.positions0[i, 1], fl.headings0[i]
        ch[i], sh[i] = fl.cos0[i], fl.sin0[i]
    # What the steps read of the named tuples, out of them once: passing a tuple on counts references to
    # every array in it (fastloop._run_one), which for the gradient planner's step cost more than its arithmetic.
    crit, c, sigma, gap2, step = lp.criterion, lp.c, lp.sigma_toa, fl.gap2, fl.step
    cos_turn, sin_turn, full_turn = fl.cos_turn, fl.sin_turn, fl.full_turn
    rad, sin_d, cos_d = fl.loiter_radius, fl.sin_half, fl.cos_half
    standoff, nf_c, nf_r, area, tol = cons.standoff, cons.no_fly_centers, cons.no_fly_radii, cons.area, cons.tol
    min_sep, max_sep = cons.min_separation, cons.max_separation
    recheck, max_splits, split, reach, log_floor = gf.recheck, gf.max_splits, gf.split, gf.reach, gf.log_floor
    ok = True
    fastloop._metrics(local, 0, ex - tx, ey - ty, ca, cb, cd, j00, j01, j11)
    local[1, 0] = closed_forms.trace_inv2(j00, j01, j10, j11)
    for k in range(1, lp.steps + 1):
        # ---- predict (mixture.gsf_predict: P_i + Q and the moments' P + Q)
        if q != 0.0:
            ca, cd = ca + q, cd + q
            for t in range(nc):
                buf[t, 2], buf[t, 4] = buf[t, 2] + q, buf[t, 4] + q
        # ---- plan from the predicted moments, clamp to the turn arcs, move; measure at the truth
        if lp.planner == 0:  # _plan_move's gradient branch, on the fields themselves
            _gradient(
                crit,
                ex,
                ey,
                ca,
                cb,
                cd,
                sx,
                sy,
                ch,
                sh,
                cos_turn,
                sin_turn,
                full_turn,
                dz2,
                n,
                m,
                r,
                pct,
                pst,
                pux,
                puy,
                prr,
            )
            moved = _fly(
                sx,
                sy,
                ch,
                sh,
                pct,
                pst,
                pwx,
                pwy,
                step,
                ex,
                ey,
                rad,
                sin_d,
                cos_d,
                standoff,
                nf_c,
                nf_r,
                area,
                min_sep,
                max_sep,
                tol,
                zones,
                pairs,
                n,
            )
        else:
            moved = _plan_move(
                lp,
                fl,
                cons,
                zones,
                pairs,
                ex,
                ey,
                ca,
                cb,
                cd,
                sx,
                sy,
                psi,
                ch,
                sh,
                desired,
                gx,
                gy,
                gh,
                zm,
                pux,
                puy,
                prr,
                pct,
                pst,
                pwx,
                pwy,
                ptarget,
                pox,
                poy,
            )
        if not moved:
            ok = False
            break
        z0, z1, ok = _measure(
            tx, ty, sx, sy, noise_m[k - 1, 0], noise_m[k - 1, 1], noise_m[k - 1, n - 1], c, sigma, dz2, gap2, ux, uy, rr
        )
        if not ok:
            break
        ht00, ht01 = ux[0] - ux[1], uy[0] - uy[1]
        ht10, ht11 = 0.0, 0.0
        if n == 3:
            ht10, ht11 = ux[0] - ux[2], uy[0] - uy[2]
        # ---- the filter: EKF for one Gaussian between rechecks, else the mixture's update
        if k == 1 and shared:  # the first update, from the nodes shared by the batch's runs
            ids = held[held_ptr[mrun] : held_ptr[mrun + 1]]
            buf = _grown(buf, 0, ids.shape[0])
            nc, ex, ey, ca, cb, cd, nis = _first_update(buf, nodes, ids, z0, z1, m, gf.log_prune)
            nxt, scr = _grown(nxt, 0, buf.shape[0]), _grown(scr, 0, buf.shape[0])
        elif nc == 1 and (
            (k - 1) % recheck != 0
            or not _one_splits(buf, z0, z1, sx, sy, dz2, n, m, r, max_splits, split, reach, log_floor)
        ):
            # _update's EKF, here (no call: see _CALLED); a due one-Gaussian run that does not split too
            _linearize_row(buf, 0, sx, sy, dz2, n)
            _, _, s00, s01, s11 = _ekf_row(buf, 0, z0, z1, m, r)
            nu0, nu1 = z0 - buf[0, 6], z1 - buf[0, 7]
            nis = _innovation_quad(s00, s01, s11, nu0, nu1, m)
            ex, ey, ca, cb, cd = buf[0, 0], buf[0, 1], buf[0, 2], buf[0, 3], buf[0, 4]
        else:
            buf, nxt, scr, nc, ex, ey, ca, cb, cd, nis = _update(
                buf, nxt, scr, nc, k - 1, z0, z1, sx, sy, dz2, n, m, r, gf
            )
        if not (math.isfinite(nis) and math.isfinite(ex) and math.isfinite(ey)):
            ok = False  # numpy keeps the predicted state (degenerate)
        if not (math.isfinite(ca) and math.isfinite(cb) and math.isfinite(cd)):
            ok = False
        if not ok:
            break
        # ---- the bound at the truth (metrics.information_step) and the metrics
        if m == 1:
            j00, j01, j10, j11 = closed_forms.information_2x1(j00, j01, j10, j11, r_inv[0], ht00, ht01)
        else:
            t00 = ht00 * r_inv[0] + ht10 * r_inv[2]  # H^T R^-1
            t01 = ht00 * r_inv[1] + ht10 * r_inv[3]
            t10 = ht01 * r_inv[0] + ht11 * r_inv[2]
            t11 = ht01 * r_inv[1] + ht11 * r_inv[3]
            j00 = j00 + (t00 * ht00 + t01 * ht10)
            j01 = j01 + (t00 * ht01 + t01 * ht11)
            j10 = j10 + (t10 * ht00 + t11 * ht10)
            j11 = j11 + (t10 * ht01 + t11 * ht11)
        fastloop._metrics(local, k, ex - tx, ey - ty, ca, cb, cd, j00, j01, j11)
        local[1, k] = closed_forms.trace_inv2(j00, j01, j10, j11)
    if not ok:
        failed[mrun] = True


def _closed_loop(fl, cons, lp, gf, noise):
    m_runs = noise.shape[0]
    values = np.full((4, lp.steps + 1, m_runs), np.nan)  # a run handed back at step k leaves k.. NaN
    failed = np.zeros(m_runs, dtype=np.bool_)
    shared, nodes, held_ptr, held = _first_step(fl, cons, lp, gf, noise)
    for i in _prange(m_runs):
        _run_one(i, fl, cons, lp, gf, noise, values, failed, shared, nodes, held_ptr, held)
    return values, failed


def _first_step(fl, cons, lp, gf, noise):
    """Step 1 up to the split, once for all runs (see _first_nodes): -> (shared, nodes, held_ptr, held);
    shared False (each run on its own) when there is nothing to share (the step's waypoints
    infeasible, no run, or the predicted grid collapses to one Gaussian)."""
    n, g, m_runs = fl.positions0.shape[0], lp.arc.shape[0], noise.shape[0]
    m, q, c0 = n - 1, lp.process_noise, gf.grid.shape[0]
    nodes = np.empty((max(8 * c0, 64), _NODE))
    held_ptr = np.zeros(m_runs + 1, dtype=np.int64)
    held = np.empty(max(m_runs * c0, 1), dtype=np.int64)
    zones = fastloop._has_zones(cons.standoff, cons.no_fly_radii, cons.area)
    pairs = cons.min_separation != -math.inf or cons.max_separation != math.inf
    sx, sy, psi = np.empty(n), np.empty(n), np.empty(n)
    ch, sh = np.empty(n), np.empty(n)  # cos and sin of the headings
    ux, uy, rr, desired = np.empty(n), np.empty(n), np.empty(n), np.empty(n)
    w = max(g, n)  # the planner's scratch
    pux, puy, prr, pct, pst = np.empty(w), np.empty(w), np.empty(w), np.empty(w), np.empty(w)
    pwx, pwy, ptarget, pox, poy = np.empty(w), np.empty(w), np.empty(w), np.empty(w), np.empty(w)
    gx, gy, gh, zm = np.empty((n, g)), np.empty((n, g)), np.empty((n, g)), np.empty((n, g))
    for i in range(n):
        sx[i], sy[i], psi[i] = fl.positions0[i, 0], fl.positions0[i, 1], fl.headings0[i]
        ch[i], sh[i] = fl.cos0[i], fl.sin0[i]
    ex, ey = lp.prior_mean[0], lp.prior_mean[1]
    ca, cb, cd = lp.prior_cov[0], lp.prior_cov[1], lp.prior_cov[2]
    if q != 0.0:
        ca, cd = ca + q, cd + q
    if m_runs == 0 or lp.steps == 0 or c0 < 2:
        return False, nodes, held_ptr, held
    if not _plan_move(
        lp,
        fl,
        cons,
        zones,
        pairs,
        ex,
        ey,
        ca,
        cb,
        cd,
        sx,
        sy,
        psi,
        ch,
        sh,
        desired,
        gx,
        gy,
        gh,
        zm,
        pux,
        puy,
        prr,
        pct,
        pst,
        pwx,
        pwy,
        ptarget,
        pox,
        poy,
    ):
        return False, nodes, held_ptr, held
    for t in range(c0):
        nodes[t, :6] = gf.grid[t]
        if q != 0.0:
            nodes[t, 2], nodes[t, 4] = nodes[t, 2] + q, nodes[t, 4] + q
        _linearize_row(nodes, t, sx, sy, fl.dz2, n)
    r = lp.r
    if _collapse(nodes.copy(), c0, sx, sy, fl.dz2, n, m, r, gf.merge, gf.turn):
        return False, nodes, held_ptr, held
    for t in range(c0):
        _node_fill(nodes, t, sx, sy, fl.dz2, n, m, r)
    z = np.zeros((m_runs, 2))
    tx, ty = lp.truth[0], lp.truth[1]
    for i in range(m_runs):
        z[i, 0], z[i, 1], _ = _measure(
            tx,
            ty,
            sx,
            sy,
            noise[i, 0, 0],
            noise[i, 0, 1],
            noise[i, 0, n - 1],
            lp.c,
            lp.sigma_toa,
            fl.dz2,
            fl.gap2,
            ux,
            uy,
            rr,
        )
    nodes, _, held = _first_nodes(nodes, c0, held_ptr, held, z, sx, sy, fl.dz2, n, m, r, gf)
    return True, nodes, held_ptr, held


def _plan_move(
    lp,
    fl,
    cons,
    zones,
    pairs,
    ex,
    ey,
    ca,
    cb,
    cd,
    sx,
    sy,
    psi,
    ch,
    sh,
    desired,
    gx,
    gy,
    gh,
    zm,
    ux,
    uy,
    rr,
    ct,
    st,
    wx,
    wy,
    target,
    ox,
    oy,
):
    """One step's planning half (loop.plan_step) from the predicted moments: the planner's desired
    headings, clamped to the turn arcs (motion.steer_and_advance), the UAVs moved (sx, sy, their headings'
    cos and sin ch, sh and, for the search, the angles psi updated).
    False where numpy's steer would search (a waypoint infeasible): nothing moved then."""
    n, m, dz2, r = sx.shape[0], sx.shape[0] - 1, fl.dz2, lp.r
    if lp.planner == 0:
        _gradient(
            lp.criterion,
            ex,
            ey,
            ca,
            cb,
            cd,
            sx,
            sy,
            ch,
            sh,
            fl.cos_turn,
            fl.sin_turn,
            fl.full_turn,
            dz2,
            n,
            m,
            r,
            ct,
            st,
            ux,
            uy,
            rr,
        )
    else:
        if not _search(
            lp, fl, cons, zones, pairs, ex, ey, ca, cb, cd, sx, sy, psi, n, m, r, desired, gx, gy, gh, zm, ox, oy
        ):
            return False
        for i in range(n):  # motion.clamp_heading
            delta = min(max(_wrap(desired[i] - psi[i]), -fl.max_turn[i]), fl.max_turn[i])
            target[i] = _wrap(psi[i] + delta)
            ct[i], st[i] = math.cos(target[i]), math.sin(target[i])
    if not _fly(
        sx,
        sy,
        ch,
        sh,
        ct,
        st,
        wx,
        wy,
        fl.step,
        ex,
        ey,
        fl.loiter_radius,
        fl.sin_half,
        fl.cos_half,
        cons.standoff,
        cons.no_fly_centers,
        cons.no_fly_radii,
        cons.area,
        cons.min_separation,
        cons.max_separation,
        cons.tol,
        zones,
        pairs,
        n,
    ):
        return False
    if lp.planner != 0:
        for i in range(n):
            psi[i] = target[i]
    return True


def _fly(
    sx,
    sy,
    ch,
    sh,
    ct,
    st,
    wx,
    wy,
    step,
    ex,
    ey,
    rad,
    sin_d,
    cos_d,
    standoff,
    nf_c,
    nf_r,
    area,
    min_sep,
    max_sep,
    tol,
    zones,
    pairs,
    n,
):
    """motion.steer_and_advance's end: the waypoints (wx, wy) one step along the headings (ct, st); if
    every margin holds, the UAVs moved there (sx, sy, ch, sh) and True, else nothing moved and False."""
    for i in range(n):
        wx[i], wy[i] = sx[i] + step[i] * ct[i], sy[i] + step[i] * st[i]
    if (zones or pairs) and not _margins_ok(
        wx, wy, ct, st, ex, ey, rad, sin_d, cos_d, standoff, nf_c, nf_r, area, min_sep, max_sep, tol, zones, pairs, n
    ):
        return False
    for i in range(n):
        sx[i], sy[i], ch[i], sh[i] = wx[i], wy[i], ct[i], st[i]
    return True


def _measure(tx, ty, sx, sy, n0, n1, n2, c, sigma, dz2, gap2, ux, uy, rr):
    """z_j = (r^1 - r^j) + c (sigma n^1 - sigma n^j) at the UAVs (sx, sy) of the emitter at the truth
    (tdoa.measure) with the standard normal draws n0, n1, n2 (UAVs 1, 2, 3), the unit vectors and slant ranges there into ux, uy, rr (the bound's H).
    -> (z_1, z_2 (0 for N = 2), False if some |z_j| passes its baseline: numpy's to reject if
    impossible, fastloop's reason); c, sigma the loop's, dz2, gap2 the fleet's."""
    n = sx.shape[0]
    for i in range(n):
        rr[i], ux[i], uy[i] = _unit(tx, ty, sx[i], sy[i], dz2[i])
    z0 = (rr[0] - rr[1]) + c * (sigma * n0 - sigma * n1)
    z1 = 0.0
    if n == 3:
        z1 = (rr[0] - rr[2]) + c * (sigma * n0 - sigma * n2)
    ok = True
    for j in range(1, n):
        bx, by = sx[0] - sx[j], sy[0] - sy[j]
        if abs(z0 if j == 1 else z1) > math.sqrt(bx * bx + by * by + gap2[j]):
            ok = False
    return z0, z1, ok


_prange = range
_closed_loop_serial = _closed_loop
_zone_margin, _pair_margin = fastloop._zone_margin, fastloop._pair_margin
# Compiled as separate functions (one call site each, or too large to inline); the rest is inlined
# into its callers (numba IR): a call that is passed arrays counts references to each of them, which
# in the per-step code cost more than the arithmetic.
_CALLED = (
    "_collapse",
    "_split",
    "_search",
    "_update",
    "_run_one",
    "_grown",
    "_first_nodes",
    "_first_update",
    "_first_step",
)
_HELPERS = (
    "_wrap",
    "_unit",
    "_predict",
    "_linearize_row",
    "_solve2",
    "_quad2",
    "_posterior",
    "_criterion_value",
    "_eigvecs",
    "_test_row",
    "_ekf_row",
    "_prune",
    "_one_splits",
    "_node_fill",
    "_first_nodes",
    "_first_update",
    "_gain_row",
    "_correct",
    "_innovation_quad",
    "_shape_row",
    "_reach",
    "_moments",
    "_collapse",
    "_grown",
    "_split",
    "_update",
    "_margins_ok",
    "_waypoint_margin",
    "_gradient",
    "_search",
    "_value3",
    "_first_below",
    "_run_one",
    "_first_step",
    "_plan_move",
    "_fly",
    "_measure",
)


def _compile() -> None:
    """Replace the kernels by their numba versions (compiled on the first call, cached on disk while
    closed_forms.py is the file fastloop pins)."""
    global _compiled, _prange, _closed_loop, _closed_loop_serial
    if _compiled:
        return
    fastloop._compile()  # numba present, closed_forms registered, fastloop's helpers jitted
    import numba

    # numba's cache of these kernels is keyed on this file only; they inline fastloop's and closed_forms'
    # functions, so it is used only while both files are the ones pinned (tests/test_fastgsf.py says when).
    cache = fastloop.closed_forms_digest() == fastloop.CLOSED_FORMS_SHA256 and fastloop_digest() == FASTLOOP_SHA256
    glb = globals()
    for name in _HELPERS:
        glb[name] = numba.njit(cache=cache, inline="never" if name in _CALLED else "always")(glb[name])
    for name in ("_zone_margin", "_pair_margin"):  # fastloop's, inlined here
        glb[name] = numba.njit(cache=cache, inline="always")(getattr(fastloop, name).py_func)
    _prange = numba.prange
    _closed_loop_serial = numba.njit(cache=cache)(fastloop._serial_copy(_closed_loop))
    _closed_loop = numba.njit(parallel=True, cache=cache)(_closed_loop)
    _compiled = True


def fastloop_digest() -> str:
    """SHA-256 of foxhunt/sim/fastloop.py (newlines normalized), the file FASTLOOP_SHA256 pins; "" if unreadable."""
    try:
        text = Path(fastloop.__file__).read_text(encoding="utf-8")
    except OSError:
        return ""
    return hashlib.sha256(text.replace("\r\n", "\n").encode()).hexdigest()


def closed_loop(problem, planner: str, criterion: str, std_normal: np.ndarray, tol: float):
    """Per-run metrics of the runs whose standard normal TOA draws are std_normal (M, K, N), as
    fastloop.closed_loop returns them: values (4, K+1, M) and failed (M,) bool (handed back)."""
    return run_kernel(gsf_inputs(problem, planner, criterion, tol), std_normal)


def run_kernel(inputs, std_normal: np.ndarray):
    """closed_loop on inputs made by gsf_inputs; std_normal (M, K, N). -> values (4, K+1, M), failed (M,)."""
    _compile()
    fl, cons, lp, gf = inputs
    std_normal = _f64(std_normal)
    n = fl.positions0.shape[0]
    if std_normal.ndim != 3 or std_normal.shape[1:] != (lp.steps, n):
        raise ValueError(f"std_normal must be (runs, {lp.steps}, {n}), got {std_normal.shape}")
    kernel = _closed_loop if len(std_normal) >= fastloop.PARALLEL_FROM else _closed_loop_serial
    return kernel(fl, cons, lp, gf, std_normal)
