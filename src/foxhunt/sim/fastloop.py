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
UAVs, in the same order, but for the turn limit, which is applied to heading
unit vectors instead of angles (no atan2, wrap, cos, sin: the same headings up
to rounding); tests/test_fastloop.py checks it against the numpy path to 1e-9.
The 2x2 closed forms (gain, Joseph update, posterior covariance, W = P D P, the
largest eigenvalue, trace J^-1, NEES, the loiter circles and clearances) are not
copies: the kernel calls foxhunt.closed_forms's functions, the ones the numpy path
calls, compiled. Two things are not written out: when a clamped desired waypoint
violates a constraint, or a measured range difference exceeds the UAVs' 3-D
distance (where a physically impossible one begins: TdoaModel.impossible), the
run stops here and is handed back (`failed`), and the caller runs it again on
the numpy path, whose search for the nearest feasible heading, or rejection of
the impossible measurement, then applies.

What the kernel reads of a Problem is `kernel_inputs` (a KernelInputs of three
named tuples, no positional argument lists), and PROBLEM_FIELDS says for every
Problem field whether the kernel reads it, refuses it (`supports` is False
unless it has the one value the kernel implements) or does not depend on it;
tests/test_fastloop.py fails when a Problem field is missing from the table.
"""

from __future__ import annotations

import functools
import hashlib
import importlib.util
import math
import types
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

import numpy as np

from foxhunt import closed_forms
from foxhunt.linalg import inv2

CRITERION_CODES = {"D": 0, "A": 1, "E": 2}
_compiled = False  # numba is imported, and the kernels below jitted, on first use only (import takes ~0.5 s)

# numba's on-disk cache of the kernels below is keyed on this file only, not on closed_forms.py,
# whose functions they inline; so the cache is used only while closed_forms.py is the one pinned
# here (tests/test_fastloop.py says when to update the pin).
CLOSED_FORMS_SHA256 = "d2bde4c40dd72008e5194c495b94c091c7aabf56c57f40087795c526becde892"


def available() -> bool:
    """Is numba installed (the optional extra `fast`)?"""
    return importlib.util.find_spec("numba") is not None


# ------------------------------------------------------------------ which Problem fields the kernel uses

READ, REFUSED, IRRELEVANT = "read", "refused", "irrelevant"


@dataclass(frozen=True)
class FieldUse:
    """How the compiled loop treats one Problem field.

    kind READ: kernel_inputs passes it to the kernel (note: into which KernelInputs fields);
    REFUSED: the kernel implements only `required`, so supports() is False for any other value;
    IRRELEVANT: no configuration the kernel supports depends on it (note: why).
    """

    kind: str
    note: str
    required: object = None  # REFUSED: the one value the kernel covers


def _read(note: str) -> FieldUse:
    return FieldUse(READ, note)


def _refused(required: object, note: str) -> FieldUse:
    return FieldUse(REFUSED, note, required)


def _irrelevant(note: str) -> FieldUse:
    return FieldUse(IRRELEVANT, note)


_NOT_EKF = "the tuning of iekf / ukf / pf; the plain EKF (estimation.method 'ekf', required) has none"
_NOT_GRADIENT = "options of the search and horizon planners; the kernel runs only 'gradient', which has none"

# Every field of sim.problem.Problem, nested dataclasses by dotted path (fields derived in
# __post_init__, e.g. TdoaModel's R, follow from the others). A new field must be
# added here (tests/test_fastloop.py fails until it is): READ if kernel_inputs passes it on,
# REFUSED with the value the kernel implements if it cannot, IRRELEVANT if nothing the
# kernel supports depends on it.
PROBLEM_FIELDS: dict[str, FieldUse] = {
    "world.steps": _read("loop.steps: K (std_normal must be (M, K, 2))"),
    "world.dt": _read("loop.process_noise, the transition's covar(world.dt) (the motion uses world.fleet.dt)"),
    "world.truth": _read("loop.truth"),
    "world.positions0": _read("fleet.positions0"),
    "world.headings0": _read("fleet.cos0, fleet.sin0"),
    "world.fleet.speed": _read("fleet.step, fleet.loiter_radius; its length N must be 2 (supports)"),
    "world.fleet.max_turn_rate": _read("fleet.cos_turn, sin_turn, full_turn, loiter_radius, sin_half, cos_half"),
    "world.fleet.altitude": _irrelevant(
        "the planned altitudes of the outputs; the measurement uses world.model.altitudes"
    ),
    "world.fleet.dt": _read("fleet.step, cos_turn, sin_turn, full_turn, loiter_radius, sin_half, cos_half"),
    "world.constraints.standoff": _read("constraints.standoff"),
    "world.constraints.min_separation": _read("constraints.min_separation"),
    "world.constraints.max_separation": _read("constraints.max_separation"),
    "world.constraints.no_fly_centers": _read("constraints.no_fly_centers"),
    "world.constraints.no_fly_radii": _read("constraints.no_fly_radii"),
    "world.constraints.area": _read("constraints.area"),
    "world.model.altitudes": _read("fleet.dz2, fleet.altitude_gap2 (the model must be a TdoaModel: supports)"),
    "world.model.sigma_toa": _read("loop.sigma_toa: the TOA noise is sigma_toa std_normal; loop.r"),
    "world.model.emitter_altitude": _read("fleet.dz2"),
    "world.model.c": _read("loop.c, loop.r"),
    "world.outlier_fraction": _refused(0.0, "the kernel draws no outliers"),
    "world.outlier_delay": _irrelevant("used only with outlier_fraction > 0, which is refused"),
    "world.position_errors": _refused(None, "the kernel's UAVs report their true positions"),
    "world.clock_errors": _refused(None, "the kernel's receivers' clocks are perfect"),
    "world.reference": _refused(None, "the kernel has no reference emitter"),
    "world.truth_velocity": _refused(None, "the kernel's emitter is static"),
    "world.truth_acceleration_std": _refused(0.0, "the kernel's emitter is static"),
    "estimation.prior_mean": _read("loop.prior_mean"),
    "estimation.prior_cov": _read("loop.prior_cov, loop.prior_info"),
    "estimation.method": _refused("ekf", "the kernel's filter is the plain EKF"),
    "estimation.params": _irrelevant(_NOT_EKF),
    "estimation.transition": _read(
        "loop.process_noise: covar(world.dt)[0, 0], the random walk's per step "
        "(a 2-D RandomWalk of a scalar diffusion: supports)"
    ),
    "estimation.gate": _refused(None, "the kernel has no NIS gate"),
    "estimation.height": _refused(None, "the kernel's emitter height is known"),
    "estimation.bias": _refused(None, "the kernel's filter has no GNSS bias states"),
    "estimation.gate_patience": _irrelevant("used only by the gate, which is refused"),
    "estimation.model": _refused(None, "the kernel's filter uses the world's TdoaModel"),
    "seed": _irrelevant("the caller draws std_normal with it (sim.problem.standard_normals)"),
    "planner_options.grid": _irrelevant(_NOT_GRADIENT),
    "planner_options.sweeps": _irrelevant(_NOT_GRADIENT),
    "planner_options.horizon": _irrelevant(_NOT_GRADIENT),
    "planner_options.iterations": _irrelevant(_NOT_GRADIENT),
    "planner_options.deadline": _irrelevant(_NOT_GRADIENT),
    "planner_options.path_weight": _irrelevant(_NOT_GRADIENT),
    "planner_options.localize_weight": _irrelevant(_NOT_GRADIENT),
    "planner_options.localize_radius": _irrelevant(_NOT_GRADIENT),
    "planner_options.localize_deadline": _irrelevant(_NOT_GRADIENT),
    "planner_options.localize_penalty": _irrelevant(_NOT_GRADIENT),
}


def field_value(obj, path: str):
    """The attribute at a dotted path ("fleet.speed") of obj."""
    return functools.reduce(getattr, path.split("."), obj)


def _is(value, required) -> bool:
    return value is None if required is None else (value is not None and bool(value == required))


def supports(problem, planner: str, criterion: str, keep_trajectories: bool) -> bool:
    """Does closed_loop cover this configuration (else simulate runs it on numpy)? Every REFUSED
    field of PROBLEM_FIELDS at its required value (the plain EKF: no NIS gate, no outliers), two
    UAVs measuring plain TDOA (a model whose `plain` says so: SPEC section 1's, which the kernel implements), the static emitter's random walk
    (`RandomWalk`, 2-D), the gradient planner with D, A or E, no trajectories."""
    refused_ok = all(
        _is(field_value(problem, path), use.required) for path, use in PROBLEM_FIELDS.items() if use.kind == REFUSED
    )
    transition = problem.estimation.transition
    return (
        refused_ok
        and problem.world.model.plain
        and problem.n_uav == 2
        and planner == "gradient"
        and criterion in CRITERION_CODES
        and not keep_trajectories
        and transition.static  # the kernel adds q I per step to a 2-D state that does not move
        and transition.ndim == 2
        and _isotropic(transition.covar(problem.world.dt))
    )


def _isotropic(q: np.ndarray) -> bool:
    """q (2, 2) [m^2] is q[0, 0] I, what the kernel's one process_noise number stands for."""
    return bool(np.array_equal(q, q[0, 0] * np.eye(2)))


# ------------------------------------------------------------------ what the kernel reads


class FleetInputs(NamedTuple):
    """The two UAVs; every field is (2,), UAV 1 then UAV 2, but positions0 (2, 2) and altitude_gap2."""

    positions0: np.ndarray  # s_0 [m]
    cos0: np.ndarray  # cos psi_0
    sin0: np.ndarray  # sin psi_0
    dz2: np.ndarray  # (z^i - z_e)^2 [m^2]
    step: np.ndarray  # v T [m]
    cos_turn: np.ndarray  # cos(omega_max T)
    sin_turn: np.ndarray  # sin(omega_max T)
    full_turn: np.ndarray  # bool: omega_max T >= pi, every heading is within reach
    loiter_radius: np.ndarray  # [m] (motion.Fleet.loiter_radius)
    sin_half: np.ndarray  # sin(Delta / 2) (motion.Fleet.loiter_half_turn)
    cos_half: np.ndarray  # cos(Delta / 2)
    altitude_gap2: float  # (z^1 - z^2)^2 [m^2], the vertical part of the squared baseline


class ConstraintInputs(NamedTuple):
    """motion.Constraints, an absent constraint as the value that never binds."""

    standoff: float  # [m] from the current estimate; 0 = none (as motion: `if cons.standoff`)
    min_separation: float  # [m]; -inf = none
    max_separation: float  # [m]; inf = none
    no_fly_centers: np.ndarray  # (Z, 2) [m]
    no_fly_radii: np.ndarray  # (Z,) [m]
    area: np.ndarray  # (4,) xmin, ymin, xmax, ymax [m]; -inf, -inf, inf, inf = none
    tol: float  # [m]: margins >= -tol count as feasible (motion.FEASIBILITY_TOL)


class LoopInputs(NamedTuple):
    """The filter, the measurements and the criterion."""

    criterion: int  # CRITERION_CODES
    steps: int  # K
    truth: np.ndarray  # (2,) [m]
    prior_mean: np.ndarray  # (2,) [m]
    prior_cov: np.ndarray  # (3,) P_0 entries 00, 01, 11 [m^2]
    prior_info: np.ndarray  # (3,) J_0 = P_0^-1 entries 00, 01, 11 [1/m^2]
    process_noise: float  # q, Q = q I [m^2 per step]: the random walk's covar(dt) = q I
    r: float  # R, the variance of the range difference [m^2]
    c: float  # propagation speed [m/s]
    sigma_toa: float  # [s]


class KernelInputs(NamedTuple):
    """Everything the compiled loop reads but the draws; its three parts go to the kernel as three
    arguments (numba compiles named tuples of arrays and scalars as they are)."""

    fleet: FleetInputs
    constraints: ConstraintInputs
    loop: LoopInputs


def _f64(x) -> np.ndarray:
    return np.ascontiguousarray(x, dtype=np.float64)


def kernel_inputs(problem, criterion: str, tol: float) -> KernelInputs:
    """The KernelInputs of a Problem (two UAVs) for criterion D, A or E and feasibility tolerance tol [m].

    Derived quantities are computed as the numpy path computes them (motion.Fleet's
    properties, linalg.inv2 of the prior), so both start from the same bits.
    """
    world, setup = problem.world, problem.estimation
    fl, cons, model = world.fleet, world.constraints, world.model
    p0, j0 = _f64(setup.prior_cov), inv2(_f64(setup.prior_cov))
    return KernelInputs(
        fleet=FleetInputs(
            positions0=_f64(world.positions0),
            cos0=_f64(np.cos(world.headings0)),
            sin0=_f64(np.sin(world.headings0)),
            dz2=_f64((model.altitudes - model.emitter_altitude) ** 2),
            step=_f64(fl.step_length),
            cos_turn=_f64(np.cos(fl.max_turn)),
            sin_turn=_f64(np.sin(fl.max_turn)),
            full_turn=np.ascontiguousarray(np.asarray(fl.max_turn) >= np.pi),
            loiter_radius=_f64(fl.loiter_radius),
            sin_half=_f64(np.sin(fl.loiter_half_turn)),  # as motion._zone_margin_cs computes them
            cos_half=_f64(np.cos(fl.loiter_half_turn)),
            altitude_gap2=float((model.altitudes[0] - model.altitudes[1]) ** 2),
        ),
        constraints=constraint_inputs(cons, tol),
        loop=LoopInputs(
            criterion=CRITERION_CODES[criterion],
            steps=int(world.steps),
            truth=_f64(world.truth),
            prior_mean=_f64(setup.prior_mean),
            prior_cov=_f64([p0[0, 0], p0[0, 1], p0[1, 1]]),
            prior_info=_f64([j0[0, 0], j0[0, 1], j0[1, 1]]),
            process_noise=float(setup.transition.covar(world.dt)[0, 0]),
            r=float(model.noise_cov()[0, 0]),
            c=float(model.c),
            sigma_toa=float(model.sigma_toa),
        ),
    )


def constraint_inputs(cons, tol: float) -> ConstraintInputs:
    """The ConstraintInputs of motion.Constraints cons and feasibility tolerance tol [m] (any number of UAVs)."""
    return ConstraintInputs(
        standoff=float(cons.standoff or 0.0),
        min_separation=-math.inf if cons.min_separation is None else float(cons.min_separation),
        max_separation=math.inf if cons.max_separation is None else float(cons.max_separation),
        no_fly_centers=_f64(np.reshape(cons.no_fly_centers, (-1, 2))),
        no_fly_radii=_f64(cons.no_fly_radii),
        area=_f64([-math.inf, -math.inf, math.inf, math.inf] if cons.area is None else np.reshape(cons.area, 4)),
        tol=float(tol),
    )


# ------------------------------------------------------------------ the kernel (jitted by _compile)


def _zone_margin(px, py, cos_h, sin_h, rad, sin_d, cos_d, ex, ey, standoff, nf_c, nf_r, area):
    """motion._zone_margin_cs for one waypoint [m]: (px, py) flown at heading (cos_h, sin_h), loiter
    radius rad and half turn (sin_d, cos_d), the estimate (ex, ey); the constraints as in
    ConstraintInputs (standoff 0, no zones, an infinite area: none)."""
    s_p, c_p, s_m, c_m = closed_forms.loiter_angles(cos_h, sin_h, sin_d, cos_d)
    best = -math.inf
    for side, sin_a, cos_a in ((1.0, s_p, c_p), (-1.0, s_m, c_m)):
        cx, cy = closed_forms.loiter_centre(px, py, sin_a, cos_a, side * rad)
        m = math.inf
        if standoff != 0.0:
            m = min(m, closed_forms.circle_clearance(cx - ex, cy - ey, standoff + rad))
        if nf_r.shape[0] > 0:
            mz = math.inf
            for z in range(nf_r.shape[0]):
                mz = min(mz, closed_forms.circle_clearance(cx - nf_c[z, 0], cy - nf_c[z, 1], nf_r[z]))
            m = min(m, mz - rad)
        if math.isfinite(area[0]):  # else there is none (all infinite)
            m = min(m, closed_forms.box_clearance(cx, cy, area[0], area[1], area[2], area[3], rad))
        best = max(best, m)
    return best


def _pair_margin(x0, y0, x1, y1, min_sep, max_sep):
    """motion.pair_margin of the two waypoints [m] (min_sep -inf, max_sep inf: none)."""
    dx, dy = x0 - x1, y0 - y1
    dd = math.sqrt(dx * dx + dy * dy)
    return np.minimum(dd - min_sep, max_sep - dd)


def _has_zones(standoff, nf_r, area):
    """motion.Constraints.has_zones of the kernel's constraints."""
    return standoff != 0.0 or nf_r.shape[0] > 0 or math.isfinite(area[0])


def _criterion_gradient(crit, a, b, d):
    """dJ/dP+ (entries 00, 01, 11) of criterion code crit at P+ = [[a, b], [b, d]] (criteria)."""
    if crit == 0:  # D: det P+ P+^-1 (d_optimality: det2 times inv2)
        det = closed_forms.det2(a, b, b, d)
        return det * (d / det), det * (-b / det), det * (a / det)
    if crit == 1:  # A: I
        return 1.0, 0.0, 1.0
    # E: v v^T with v the top eigenvector, chosen and normalized as linalg.eig2_max
    lam, half = closed_forms.eig2_max_value(a, b, d)
    if half >= 0:
        v0, v1 = lam - d, b
    else:
        v0, v1 = b, lam - a
    nv = math.sqrt(v0 * v0 + v1 * v1)
    if nv == 0.0:
        v0, v1 = 1.0, 0.0
    else:
        v0, v1 = v0 / nv, v1 / nv
    return v0 * v0, v0 * v1, v1 * v1


def _metrics(local, k, e0, e1, pa, pb, pd, ja, jb, jd):
    """Slot k of one run's metrics (metrics.MetricSums order): |e|^2, trace J^-1, NEES, sqrt trace P."""
    local[0, k] = e0 * e0 + e1 * e1
    local[1, k] = closed_forms.trace_inv2(ja, jb, jb, jd)
    local[2, k] = closed_forms.quad_inv2(pa, pb, pb, pd, e0, e1)
    local[3, k] = math.sqrt(pa + pd)


def _run_one(m, fl, cons, lp, noise, values, failed):
    """Run m of the draws noise (M, K, 2); its metrics into values[:, :, m] (4, K+1), or failed[m] = True
    if handed back. fl, cons, lp: the FleetInputs, ConstraintInputs, LoopInputs."""
    # Everything out of the named tuples once per run: numba counts references to every array in
    # a tuple each time the tuple is passed on, which inside the loop costs more than the arithmetic.
    dz2, step, full_turn, cos_turn, sin_turn = fl.dz2, fl.step, fl.full_turn, fl.cos_turn, fl.sin_turn
    gap2 = fl.altitude_gap2
    rad0, sin_d0, cos_d0 = fl.loiter_radius[0], fl.sin_half[0], fl.cos_half[0]
    rad1, sin_d1, cos_d1 = fl.loiter_radius[1], fl.sin_half[1], fl.cos_half[1]
    standoff, nf_c, nf_r, area = cons.standoff, cons.no_fly_centers, cons.no_fly_radii, cons.area
    min_sep, max_sep, tol = cons.min_separation, cons.max_separation, cons.tol
    crit, q, r, c, sigma = lp.criterion, lp.process_noise, lp.r, lp.c, lp.sigma_toa
    zones = _has_zones(standoff, nf_r, area)
    pairs = min_sep != -math.inf or max_sep != math.inf
    w_info = 1.0 / r  # R^-1 for the 1x1 R
    noise_m, local = noise[m], values[:, :, m]
    sx, sy, ch, sh = np.empty(2), np.empty(2), np.empty(2), np.empty(2)  # positions, heading unit vectors
    ux, uy, rr = np.empty(2), np.empty(2), np.empty(2)
    cos_t, sin_t, gx, gy = np.empty(2), np.empty(2), np.empty(2), np.empty(2)
    tx0, ty0 = lp.truth[0], lp.truth[1]
    ex, ey = lp.prior_mean[0], lp.prior_mean[1]
    pa, pb, pd = lp.prior_cov[0], lp.prior_cov[1], lp.prior_cov[2]
    ja, jb, jd = lp.prior_info[0], lp.prior_info[1], lp.prior_info[2]
    for i in range(2):
        sx[i], sy[i], ch[i], sh[i] = fl.positions0[i, 0], fl.positions0[i, 1], fl.cos0[i], fl.sin0[i]
    ok = True
    _metrics(local, 0, ex - tx0, ey - ty0, pa, pb, pd, ja, jb, jd)
    for k in range(1, lp.steps + 1):
        # P^- = P + Q
        if q != 0.0:
            pa, pd = pa + q, pd + q
        # ---- planner gradient: -dJ/ds^i at s_{k-1}, H at the estimate
        for i in range(2):
            dx, dy = ex - sx[i], ey - sy[i]
            rr[i] = math.sqrt(dx * dx + dy * dy + dz2[i])
            ux[i], uy[i] = dx / rr[i], dy / rr[i]
        h0, h1 = ux[0] - ux[1], uy[0] - uy[1]
        a, b, d = closed_forms.posterior_2x1(pa, pb, pd, h0, h1, r)  # P+
        d00, d01, d11 = _criterion_gradient(crit, a, b, d)
        w00, w01, w11 = closed_forms.sandwich2(a, b, d, d00, d01, d11)
        hw0, hw1 = closed_forms.sym_matvec2(w00, w01, w11, h0, h1)
        bw0, bw1 = hw0 / r, hw1 / r  # B = R^-1 H W
        for i in range(2):
            cx, cy = (bw0, bw1) if i == 0 else (-bw0, -bw1)
            gx[i], gy[i] = closed_forms.los_gradient(ux[i], uy[i], rr[i], cx, cy)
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
        if zones:
            m0 = _zone_margin(
                px=wx0,
                py=wy0,
                cos_h=cos_t[0],
                sin_h=sin_t[0],
                rad=rad0,
                sin_d=sin_d0,
                cos_d=cos_d0,
                ex=ex,
                ey=ey,
                standoff=standoff,
                nf_c=nf_c,
                nf_r=nf_r,
                area=area,
            )
            m1 = _zone_margin(
                px=wx1,
                py=wy1,
                cos_h=cos_t[1],
                sin_h=sin_t[1],
                rad=rad1,
                sin_d=sin_d1,
                cos_d=cos_d1,
                ex=ex,
                ey=ey,
                standoff=standoff,
                nf_c=nf_c,
                nf_r=nf_r,
                area=area,
            )
            if not (m0 >= -tol and m1 >= -tol):
                ok = False
        if pairs and not (_pair_margin(wx0, wy0, wx1, wy1, min_sep=min_sep, max_sep=max_sep) >= -tol):
            ok = False
        if not ok:
            break
        ch[0], sh[0], ch[1], sh[1] = cos_t[0], sin_t[0], cos_t[1], sin_t[1]
        sx[0], sy[0], sx[1], sy[1] = wx0, wy0, wx1, wy1
        # ---- measure at the truth: z = (r1 - r2) + c (n1 - n2)
        for i in range(2):
            dx, dy = tx0 - sx[i], ty0 - sy[i]
            rr[i] = math.sqrt(dx * dx + dy * dy + dz2[i])
            ux[i], uy[i] = dx / rr[i], dy / rr[i]
        z = (rr[0] - rr[1]) + c * (sigma * noise_m[k - 1, 0] - sigma * noise_m[k - 1, 1])
        # A physically impossible z (TdoaModel.impossible: beyond the 3-D baseline + 5 sigma) is
        # numpy's to reject: hand the run back when |z| passes the baseline alone. That covers
        # every impossible z whatever the rounding (|r1 - r2| <= baseline: only the noise gets
        # there; in 2000 runs of the default and tight scenarios |z| stayed >= 180 sigma below
        # it), and numpy decides.
        bx, by = sx[0] - sx[1], sy[0] - sy[1]
        if abs(z) > math.sqrt(bx * bx + by * by + gap2):
            ok = False
            break
        ht0, ht1 = ux[0] - ux[1], uy[0] - uy[1]
        # ---- EKF update at the new positions (estimators.ekf_update, linalg._joseph_update_2x1)
        for i in range(2):
            dx, dy = ex - sx[i], ey - sy[i]
            rr[i] = math.sqrt(dx * dx + dy * dy + dz2[i])
            ux[i], uy[i] = dx / rr[i], dy / rr[i]
        h0, h1 = ux[0] - ux[1], uy[0] - uy[1]
        nu = z - (rr[0] - rr[1])
        k0, k1, _ = closed_forms.gain_2x1(pa, pb, pd, h0, h1, r)
        ex, ey = ex + k0 * nu, ey + k1 * nu
        pa, pb, pd = closed_forms.joseph_2x1(pa, pb, pd, k0, k1, h0, h1, r)
        # ---- information at the truth (metrics.information_step) and the metrics
        ja, jb, _, jd = closed_forms.information_2x1(ja, jb, jb, jd, w_info, ht0, ht1)
        _metrics(local, k, ex - tx0, ey - ty0, pa, pb, pd, ja, jb, jd)
    if not ok:
        failed[m] = True


def _closed_loop(fl, cons, lp, noise):
    # The three named tuples come separately: numba's parallel loops take flat tuples of
    # arrays as arguments, not nested ones. Each has its own type, so a mix-up does not compile.
    m_runs = noise.shape[0]
    values = np.full((4, lp.steps + 1, m_runs), np.nan)  # a run handed back at step k leaves k.. NaN
    failed = np.zeros(m_runs, dtype=np.bool_)
    for m in _prange(m_runs):
        _run_one(m, fl, cons, lp, noise, values, failed)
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


def closed_forms_digest() -> str:
    """SHA-256 of foxhunt/closed_forms.py (newlines normalized), the file CLOSED_FORMS_SHA256 pins; "" if unreadable."""
    try:
        text = Path(closed_forms.__file__).read_text(encoding="utf-8")
    except OSError:
        return ""
    return hashlib.sha256(text.replace("\r\n", "\n").encode()).hexdigest()


def _compile() -> None:
    """Replace the kernels by their numba versions (compiled on the first call, cached on disk)."""
    global _compiled, _prange, _zone_margin, _pair_margin, _has_zones, _criterion_gradient, _metrics
    global _run_one, _closed_loop, _closed_loop_serial
    global _exponent_range, _exponent_range_serial, _bin_values, _bin_values_serial
    if _compiled:
        return
    if not available():
        raise RuntimeError("backend 'numba' needs the optional extra: pip install 'foxhunt[fast]'")
    import numba
    from numba.extending import register_jitable

    # The kernel calls closed_forms' functions themselves; inlined into it (numba IR), as are the
    # helpers below, which is as fast as the formulas written out in place.
    for fn in closed_forms.FUNCTIONS:
        register_jitable(fn)
    cache = closed_forms_digest() == CLOSED_FORMS_SHA256  # a cache built on another closed_forms.py would be stale
    _prange = numba.prange
    inline = numba.njit(cache=cache)
    _zone_margin, _pair_margin, _has_zones = inline(_zone_margin), inline(_pair_margin), inline(_has_zones)
    _criterion_gradient, _metrics = inline(_criterion_gradient), inline(_metrics)
    _run_one = numba.njit(cache=cache)(_run_one)
    # The serial variants are compiled from copies named *_serial: numba names its on-disk
    # cache entries after the function's qualified name (not the parallel flag), so a copy
    # has entries of its own and never loads the parallel variant's machine code.
    _closed_loop_serial = numba.njit(cache=cache)(_serial_copy(_closed_loop))  # prange is range here
    _closed_loop = numba.njit(parallel=True, cache=cache)(_closed_loop)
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
    runs handed back to the numpy path; the values of such a run are those of the
    numpy path up to the step where it was handed back, NaN from there on.
    """
    return run_kernel(kernel_inputs(problem, criterion, tol), std_normal)


def run_kernel(inputs: KernelInputs, std_normal: np.ndarray):
    """closed_loop on inputs made by kernel_inputs; std_normal (M, K, 2). -> values (4, K+1, M), failed (M,)."""
    _compile()
    std_normal = _f64(std_normal)
    if std_normal.ndim != 3 or std_normal.shape[1:] != (inputs.loop.steps, 2):
        raise ValueError(f"std_normal must be (runs, {inputs.loop.steps}, 2), got {std_normal.shape}")
    kernel = _closed_loop if len(std_normal) >= PARALLEL_FROM else _closed_loop_serial
    return kernel(inputs.fleet, inputs.constraints, inputs.loop, std_normal)
