"""Planners (SPEC section 4), registered by name.

A planner maps the state before step k to desired headings (M, N) [rad];
`motion.steer` then clamps them to the turn arcs and enforces the constraints,
the same way for every planner. Adding a planner is one function and one
decorator line.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from foxhunt.linalg import inv2, posterior_covariance, wrap_angle
from foxhunt.models.base import MeasurementModel
from foxhunt.planning import criteria, motion
from foxhunt.planning.motion import Constraints, Fleet, loiter_sides


@dataclass(frozen=True)
class PlanState:
    """What a planner sees before step k (all batched over M runs). Whatever the estimator's state holds
    beyond the position (the UAVs' GNSS bias states, estimators.gnss_bias), the planner sees the position's
    mean and its marginal covariance block (Estimator.moments), and plans with the filter's 2-D model
    (PlanContext.model: a bias's variance folded into R)."""

    k: int  # the step being planned, 1..K
    estimate: np.ndarray  # p_hat_{k-1} (M, 2) [m]
    cov_prior: np.ndarray  # P^- = P_{k-1} + Q (M, 2, 2) [m^2]
    positions: np.ndarray  # s_{k-1} (M, N, 2) [m]
    headings: np.ndarray  # psi_{k-1} (M, N) [rad]


@dataclass(frozen=True)
class PlannerOptions:
    """The `[planner]` tuning keys (scenario.PlannerCfg validates them)."""

    grid: int = 9  # search: headings per turn arc, odd >= 3 (docs/planners.md: within 0.1 % of the arc optimum)
    sweeps: int = 3  # search, N > 2: coordinate-wise passes over the UAVs
    horizon: int = 5  # horizon: H, steps planned ahead
    iterations: int = (
        8  # horizon, mission, clairvoyant: optimizer iterations per step (horizon: 4x on the cold start; mission: 3x)
    )
    deadline: float | None = None  # mission: the time [s] whose covariance counts (None: the mission's end)
    path_weight: float = 1.0  # mission: weight of the average log criterion over the plan beside the end's
    localize_weight: float = 0.0  # mission: weight of each step before sqrt(trace P) < localize_radius (0: off)
    localize_radius: float = 50.0  # mission: [m] localized: sqrt(trace P) below this
    localize_deadline: float | None = None  # mission: [s] localized by then (None: when gradient would be)
    localize_penalty: float = 10.0  # mission: mu of the deadline's penalty (0: no deadline)


@dataclass(frozen=True)
class PlanContext:
    """What stays fixed over a run, and the planner's memory across the steps of one simulate call."""

    fleet: Fleet
    constraints: Constraints
    criterion: str
    model: MeasurementModel  # what the UAVs measure (H, R and dH/ds at candidate positions)
    prior_mean: np.ndarray  # (M, 2) [m]
    initial_headings: np.ndarray  # (M, N) [rad]
    options: PlannerOptions = field(default_factory=PlannerOptions)
    # Q per step (2, 2) [m^2]: the position block of the estimator's transition's covar(dt)
    process_cov: np.ndarray = field(default_factory=lambda: np.zeros((2, 2)))
    steps: int = 0  # K, the mission's last step
    truth: np.ndarray | None = (
        None  # (M, 2) [m]: only a planner told the truth (clairvoyant) reads it; None outside simulation
    )
    # Per-run state a planner keeps from step to step (e.g. horizon's plan, (M, H, N)); one
    # dict per simulate call, every entry batched over the same M runs.
    memory: dict = field(default_factory=dict)


PlannerFn = Callable[[PlanState, PlanContext], np.ndarray]
# PlanContext.memory[PREPARED + name]: planner `name`'s plan (M, L, N) made before the first
# observation (the real-time engine's start); the planner may refine it instead of a cold start
PREPARED = "prepared:"


@dataclass(frozen=True)
class Planner:
    name: str
    fn: PlannerFn
    uses_criterion: bool
    told_truth: bool = False  # reads PlanContext.truth: simulation only, never a real flight


PLANNERS: dict[str, Planner] = {}


def register_planner(
    name: str, uses_criterion: bool = False, told_truth: bool = False
) -> Callable[[PlannerFn], PlannerFn]:
    def deco(fn: PlannerFn) -> PlannerFn:
        PLANNERS[name] = Planner(name, fn, uses_criterion, told_truth)
        return fn

    return deco


def get_planner(name: str) -> Planner:
    try:
        return PLANNERS[name]
    except KeyError:
        raise ValueError(f"unknown planner {name!r}; choose from {', '.join(PLANNERS)}") from None


@register_planner("gradient", uses_criterion=True)
def gradient(state: PlanState, ctx: PlanContext) -> np.ndarray:
    """The paper's method: head along -dJ/ds^i evaluated at the current positions.

    Where the gradient vanishes (or is not finite: a degenerate estimate) the UAV keeps its heading.
    """
    _, g = criteria.criterion_gradient(ctx.criterion, state.cov_prior, state.estimate, state.positions, ctx.model)
    desired = np.arctan2(-g[..., 1], -g[..., 0])
    return np.where(np.any(g != 0.0, axis=-1) & np.all(np.isfinite(g), axis=-1), desired, state.headings)


@register_planner("straight")
def straight(state: PlanState, ctx: PlanContext) -> np.ndarray:
    """Keep the initial headings."""
    return ctx.initial_headings


def _circle_guidance(center: np.ndarray, state: PlanState, ctx: PlanContext) -> np.ndarray:
    """Vector field that flies at `center` (M, 2) and then circles it counter-clockwise.

    Orbit radius rho = max(standoff, turn radius). At distance d from the centre
    the desired heading is theta + pi/2 + atan((d - rho) / turn radius), theta the
    bearing from the centre: straight at the centre far out, tangent on the circle,
    outward inside it.
    """
    fleet = ctx.fleet
    rho = np.maximum(ctx.constraints.standoff or 0.0, fleet.turn_radius)  # (N,)
    rel = state.positions - center[:, None, :]
    d = np.linalg.norm(rel, axis=-1)
    theta = np.arctan2(rel[..., 1], rel[..., 0])
    return theta + 0.5 * np.pi + np.arctan((d - rho) / fleet.turn_radius)


@register_planner("toward")
def toward(state: PlanState, ctx: PlanContext) -> np.ndarray:
    """Fly at the current estimate, then circle it at the standoff distance."""
    return _circle_guidance(state.estimate, state, ctx)


@register_planner("orbit")
def orbit(state: PlanState, ctx: PlanContext) -> np.ndarray:
    """Circle the prior mean at the standoff distance."""
    return _circle_guidance(ctx.prior_mean, state, ctx)


# --------------------------------------------------------------------------- search


def arc_grid(headings: np.ndarray, fleet: Fleet, points: int) -> np.ndarray:
    """`points` headings evenly across each UAV's turn arc, edges included.

    headings (M, N) [rad] -> (M, N, G) [rad], unwrapped around the current
    heading; the middle one (G odd) is straight ahead. The arc half-width is
    min(omega_max T, pi) (a wider arc is the whole circle).
    """
    half = np.minimum(fleet.max_turn, np.pi)
    return headings[..., None] + np.linspace(-1.0, 1.0, points) * half[:, None]


def search_headings(state: PlanState, ctx: PlanContext, points: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The grid optimum of the one-step criterion over the turn arcs, and its value.

    N = 2: jointly over the G x G heading pairs; N > 2: coordinate-wise, UAV by UAV
    with the others held at their current choice (straight ahead at first), for
    `sweeps` passes. Candidates are those of motion's exact feasibility rule
    (turn circle clear of the zones and inside the area, separations between the
    waypoints, margins >= -FEASIBILITY_TOL); a run where no candidate is feasible
    goes to motion.steer, which takes the least-bad heading and flags the step.
    Returns headings (M, N) [rad] and J at them (M,) (NaN where steer decided).
    """
    points = ctx.options.grid if points is None else points
    fleet, cons = ctx.fleet, ctx.constraints
    psi0, s0, est = state.headings, state.positions, state.estimate
    grid = arc_grid(psi0, fleet, points)  # (M, N, G)
    pos = motion.advance(s0[:, :, None, :], grid, fleet.step_length[:, None])  # (M, N, G, 2)
    m, n = psi0.shape
    rows = np.arange(m)
    if n == 2:
        h, r = _pair_jacobians(ctx.model, est, pos)  # (M, G, G, m, 2): UAV 1's j1 x UAV 2's j2
        value = criteria.get_criterion(ctx.criterion)(posterior_covariance(state.cov_prior[:, None, None], h, r))[0]
        margin = np.minimum(
            np.minimum(
                _zone_margins(pos[:, 0], grid[:, 0], 0, est, ctx)[:, :, None],
                _zone_margins(pos[:, 1], grid[:, 1], 1, est, ctx)[:, None, :],
            ),
            motion.pair_margin(pos[:, 0, :, None, :], pos[:, 1, None, :, None, :], cons),
        )
        best = np.argmin(np.where(margin >= -motion.FEASIBILITY_TOL, value, np.inf).reshape(m, -1), axis=1)
        j1, j2 = np.divmod(best, points)
        out = np.stack([grid[rows, 0, j1], grid[rows, 1, j2]], axis=-1)
        ok = margin[rows, j1, j2] >= -motion.FEASIBILITY_TOL
        j = value[rows, j1, j2]
    else:
        out = psi0.copy()
        for _ in range(ctx.options.sweeps):
            for i in range(n):
                others_idx = [q for q in range(n) if q != i]
                others = motion.advance(s0[:, others_idx], out[:, others_idx], fleet.step_length[others_idx])
                cand = np.repeat(motion.advance(s0, out, fleet.step_length)[:, None], points, axis=1)  # (M, G, N, 2)
                cand[:, :, i] = pos[:, i]
                value = criteria.criterion_value(
                    ctx.criterion, state.cov_prior[:, None], est[:, None], cand, ctx.model
                )  # (M, G)
                margin = motion.waypoint_margin(s0[:, i], grid[:, i], i, others, est, fleet, cons)
                feasible = margin >= -motion.FEASIBILITY_TOL
                pick = np.where(
                    feasible.any(axis=1),
                    np.argmin(np.where(feasible, value, np.inf), axis=1),
                    np.argmax(margin, axis=1),
                )
                out[:, i] = grid[rows, i, pick]
        final = motion.advance(s0, out, fleet.step_length)
        ok = np.ones(m, dtype=bool)
        for i in range(n):
            others_idx = [q for q in range(n) if q != i]
            mi = motion.waypoint_margin(s0[:, i], out[:, i : i + 1], i, final[:, others_idx], est, fleet, cons)[:, 0]
            ok &= mi >= -motion.FEASIBILITY_TOL
        j = criteria.criterion_value(ctx.criterion, state.cov_prior, est, final, ctx.model)
    out = wrap_angle(out)
    bad = np.flatnonzero(~ok)
    if bad.size:
        out[bad], _ = motion.steer(out[bad], psi0[bad], s0[bad], est[bad], fleet, cons)
        j = np.where(ok, j, np.nan)
    return out, j


def _pair_jacobians(model, est: np.ndarray, pos: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """H and R at the estimate est (M, 2) for every pair of two UAVs' candidate waypoints pos (M, 2, G, 2):
    -> H (M, G, G, m, 2), R. A model whose R is constant may offer `pair_jacobians(p, pos)`, which
    works per UAV (2 G evaluations, not 2 G^2); any other gets the G x G pairs evaluated whole."""
    if model.constant_noise and hasattr(model, "pair_jacobians"):
        return model.pair_jacobians(est, pos), model.noise_cov(est, pos[:, :, 0])
    pairs = np.stack(np.broadcast_arrays(pos[:, 0, :, None], pos[:, 1, None, :]), axis=-2)  # (M, G, G, 2, 2)
    lin = model.linearize(est[:, None, None], pairs)
    return lin.jac, lin.noise


def _zone_margins(pos: np.ndarray, heading: np.ndarray, i: int, est: np.ndarray, ctx: PlanContext) -> np.ndarray:
    """motion's turn-circle zone margin of UAV i at waypoints pos (M, G, 2) flown at heading (M, G) -> (M, G)."""
    f = ctx.fleet
    return motion.zone_margin(pos, heading, f.loiter_radius[i], est[:, None, :], ctx.constraints, f.loiter_half_turn[i])


@register_planner("search", uses_criterion=True)
def search(state: PlanState, ctx: PlanContext) -> np.ndarray:
    """The best headings over a grid of each UAV's turn arc (`grid` headings per arc), one step ahead.

    Joint over both UAVs for N = 2, coordinate-wise for N > 2 (see
    search_headings). The headings are feasible already, so steering keeps them.
    """
    return search_headings(state, ctx)[0]


# --------------------------------------------------------------------------- horizon

PENALTY_WEIGHT = (
    1.0  # horizon: weight of sum (violation / v T)^2 against log J (one step length of violation costs a factor e)
)


def horizon_objective(x: np.ndarray, state: PlanState, ctx: PlanContext) -> tuple[np.ndarray, np.ndarray]:
    """Objective of the receding-horizon plan and its analytic gradient.

    x (M, H, N) in [-1, 1]: the heading changes Delta_l = x_l min(omega_max T, pi)
    for steps l = 1..H. Motion: psi_l = psi_0 + sum_{j<=l} Delta_j,
    s_l = s_0 + sum_{j<=l} v T [cos psi_j, sin psi_j]. Covariance, with H_l at the
    current estimate (held fixed while planning): P_1^- = state.cov_prior,
    P_l^+ = (P_l^-^-1 + H_l^T R^-1 H_l)^-1, P_{l+1}^- = P_l^+ + Q. Objective
      F = log J(P_H^+) + PENALTY_WEIGHT sum_{l,i} (max(0, -m_l^i) / v_i T)^2
    with m the constraint margins of every planned waypoint (the turn-circle zone
    margin of motion.zone_margin per UAV, and each separation margin per pair).
    Gradient by reverse mode: with Gbar = dF/dP_l^+ and W = P_l^+ Gbar P_l^+,
    dF/dY_l = -W gives dF/ds_l (criteria.position_gradient) and
    dF/dP_l^- = P_l^-^-1 W P_l^-^-1 = dF/dP_{l-1}^+; then through the motion,
    dF/dpsi_j = sum_{l>=j} v T <dF/ds_l, [-sin psi_j, cos psi_j]> (+ the penalty's
    direct heading terms), dF/dDelta_j = sum_{l>=j} dF/dpsi_l.
    Returns F (M,) and dF/dx (M, H, N).
    """
    fleet, model = ctx.fleet, ctx.model
    psi, cos, sin, s = motion.plan_rollout(x, state.positions, state.headings, fleet)  # (M, H, N), (M, H, N, 2)
    lin = model.linearize(state.estimate[:, None, :], s)
    h = lin.jac  # (M, H, m, 2)
    r = np.broadcast_to(lin.noise, h.shape[:-2] + lin.noise.shape[-2:])  # R at every planned step
    q = ctx.process_cov
    p_minus, p_plus = [state.cov_prior], []
    for ell in range(x.shape[1]):
        p_plus.append(posterior_covariance(p_minus[-1], h[:, ell], r[:, ell]))
        p_minus.append(p_plus[-1] + q)
    value, dj = criteria.get_criterion(ctx.criterion)(p_plus[-1])
    f = np.log(value)
    gbar = dj / value[:, None, None]
    w = np.empty(p_plus[0].shape[:1] + (x.shape[1], 2, 2))  # (M, H, 2, 2): dF/dY_l = -W_l
    for ell in reversed(range(x.shape[1])):
        w[:, ell] = p_plus[ell] @ gbar @ p_plus[ell]
        if ell:
            p_inv = inv2(p_minus[ell])
            gbar = p_inv @ w[:, ell] @ p_inv
    ds = criteria.position_gradient(model, lin, w)  # all planned steps at once
    pen, ds_pen, dpsi = _plan_penalty(s, psi, state.estimate, ctx)
    return f + pen, motion.plan_rollout_vjp(ds + ds_pen, dpsi, cos, sin, fleet)


def _plan_penalty(s: np.ndarray, psi: np.ndarray, est: np.ndarray, ctx: PlanContext):
    """PENALTY_WEIGHT sum (max(0, -m) / v T)^2 over the planned waypoints, and its gradient.

    s (M, H, N, 2) [m], psi (M, H, N) [rad], est (M, 2) [m]. The zone margin is
    motion.zone_margin's (better of the two loiter circles, each the smallest
    clearance over standoff, no-fly circles and area walls); its gradient is that
    of the active side and constraint (piecewise smooth). Pair margins enter per
    pair and per separation bound. -> pen (M,), dpen/ds (M, H, N, 2), dpen/dpsi (M, H, N).
    """
    fleet, cons = ctx.fleet, ctx.constraints
    pen = np.zeros(s.shape[0])
    ds = np.zeros_like(s)
    dpsi = np.zeros_like(psi)
    step = fleet.step_length
    if cons.has_zones:
        zm = zone_margins(s, psi, est[:, None, None, :], fleet, cons)
        viol = np.maximum(-zm, 0.0) / step
        pen += PENALTY_WEIGHT * np.sum(viol * viol, axis=(1, 2))
        # the gradient only where some zone is violated (elsewhere dpen/dm = 0): usually a few waypoints
        hit = np.any(zm < 0.0, axis=-1)  # (M, H)
        if hit.any():
            _, dm_ds, dm_dpsi = zone_margin_gradient(
                s[hit], psi[hit], np.broadcast_to(est[:, None, None, :], s.shape)[hit], fleet, cons
            )
            dv = (-2.0 * PENALTY_WEIGHT * viol / step)[hit]  # dpen/dm
            ds[hit] += dv[..., None] * dm_ds
            dpsi[hit] += dv * dm_dpsi
    if cons.has_pairs:
        n = s.shape[2]
        for i in range(n):
            for j in range(i + 1, n):
                d_vec = s[:, :, i] - s[:, :, j]
                d = np.linalg.norm(d_vec, axis=-1)
                unit = d_vec / np.maximum(d, 1e-9)[..., None]
                scale = 0.5 * (step[i] + step[j])
                for bound, sign in ((cons.min_separation, 1.0), (cons.max_separation, -1.0)):
                    if bound is None:
                        continue
                    viol = np.maximum(-sign * (d - bound), 0.0) / scale  # margin sign * (d - bound)
                    pen += PENALTY_WEIGHT * np.sum(viol * viol, axis=1)
                    g = (-2.0 * PENALTY_WEIGHT * viol / scale * sign)[..., None] * unit  # dpen/ds_i
                    ds[:, :, i] += g
                    ds[:, :, j] -= g
    return pen, ds, dpsi


def zone_margins(s: np.ndarray, psi: np.ndarray, est: np.ndarray, fleet: Fleet, cons: Constraints) -> np.ndarray:
    """zone_margin_gradient's margin (..., N) [m] alone, by the same arithmetic (the same numbers)."""
    rho, half = fleet.loiter_radius, fleet.loiter_half_turn  # (N,)
    sx, sy = s[..., 0], s[..., 1]
    best = np.full(psi.shape, -np.inf)
    for side, sin_a, cos_a in loiter_sides(np.cos(psi), np.sin(psi), half):
        sr = side * rho
        cx, cy = sx + sr * -sin_a, sy + sr * cos_a
        cand = []
        if cons.standoff:
            rx, ry = cx - est[..., 0], cy - est[..., 1]
            cand.append(np.sqrt(rx * rx + ry * ry) - (cons.standoff + rho))
        for zc, zr in zip(cons.no_fly_centers, cons.no_fly_radii):
            rx, ry = cx - zc[0], cy - zc[1]
            cand.append(np.sqrt(rx * rx + ry * ry) - zr - rho)
        if cons.area is not None:
            (x0, y0), (x1, y1) = cons.area
            cand += [cx - x0 - rho, cy - y0 - rho, x1 - cx - rho, y1 - cy - rho]
        m = cand[0]
        for c in cand[1:]:
            m = np.minimum(m, c)
        best = np.maximum(best, m)
    return best


def zone_margin_gradient(s: np.ndarray, psi: np.ndarray, est: np.ndarray, fleet: Fleet, cons: Constraints):
    """motion.zone_margin at the loiter circles of waypoints s (..., N, 2) flown at psi (..., N),
    with its gradient with respect to s and psi. est broadcasts to s.

    Loiter circle on side sigma = +-1: c = s + sigma rho n(psi + sigma delta),
    n(a) = [-sin a, cos a], so dc/ds = I, dc/dpsi = sigma rho [-cos a, -sin a].
    On the x and y components with a running minimum over the constraints (the first of equal
    margins kept, as an argmin would): the same numbers as stacking the candidates and gathering
    the smallest, without the stacked copies (this is most of a plan penalty's time).
    -> margin (..., N) [m], d/ds (..., N, 2), d/dpsi (..., N).
    """
    rho, half = fleet.loiter_radius, fleet.loiter_half_turn  # (N,)
    sx, sy = s[..., 0], s[..., 1]
    best = np.full(psi.shape, -np.inf)
    best_gx, best_gy = np.zeros(psi.shape), np.zeros(psi.shape)  # dm/dc on the better side
    best_ex, best_ey = np.zeros(psi.shape), np.zeros(psi.shape)  # dc/dpsi on the better side
    for side, sin_a, cos_a in loiter_sides(np.cos(psi), np.sin(psi), half):  # a = psi + side delta, as motion
        sr = side * rho
        cx, cy = sx + sr * -sin_a, sy + sr * cos_a
        low: list = []  # [margin, dm/dc x, dm/dc y] of the smallest margin so far, each (..., N)

        def keep(cm, cgx, cgy, low=low):
            if not low:
                low.extend([cm, cgx, cgy])
                return
            lower = cm < low[0]
            low[:] = [np.where(lower, cm, low[0]), np.where(lower, cgx, low[1]), np.where(lower, cgy, low[2])]

        if cons.standoff:
            rx, ry = cx - est[..., 0], cy - est[..., 1]
            d = np.sqrt(rx * rx + ry * ry)
            keep(d - (cons.standoff + rho), rx / d, ry / d)
        for zc, zr in zip(cons.no_fly_centers, cons.no_fly_radii):
            rx, ry = cx - zc[0], cy - zc[1]
            d = np.sqrt(rx * rx + ry * ry)
            keep(d - zr - rho, rx / d, ry / d)
        if cons.area is not None:
            (x0, y0), (x1, y1) = cons.area
            for val, (ex, ey) in (
                (cx - x0, (1.0, 0.0)),
                (cy - y0, (0.0, 1.0)),
                (x1 - cx, (-1.0, 0.0)),
                (y1 - cy, (0.0, -1.0)),
            ):
                keep(val - rho, np.full(psi.shape, ex), np.full(psi.shape, ey))
        m, gx, gy = low
        better = m > best
        best = np.where(better, m, best)
        best_gx, best_gy = np.where(better, gx, best_gx), np.where(better, gy, best_gy)
        best_ex, best_ey = np.where(better, sr * -cos_a, best_ex), np.where(better, sr * -sin_a, best_ey)
    return best, np.stack([best_gx, best_gy], axis=-1), best_gx * best_ex + best_gy * best_ey


def horizon_plan(state: PlanState, ctx: PlanContext, x0: np.ndarray, iterations: int):
    """Minimize horizon_objective over x in [-1, 1]^(H x N) per run, from x0 (M, H, N).

    Projected, normalized gradient descent with a step size per run: try
    x - alpha g / max|g|, clipped to the box; keep it and grow alpha by 1.5 if F
    went down, else keep x and halve alpha. Each run follows its own path (no
    quantity is shared across the batch), so run m gets the same plan alone or
    in a batch. -> x (M, H, N), F (M,).
    """
    x = x0
    f, g = horizon_objective(x, state, ctx)
    alpha = np.full(len(x), 0.5)
    for _ in range(iterations):
        gmax = np.max(np.abs(g), axis=(1, 2))
        direction = g / np.where(gmax > 0, gmax, 1.0)[:, None, None]
        trial = np.clip(x - alpha[:, None, None] * direction, -1.0, 1.0)
        ft, gt = horizon_objective(trial, state, ctx)
        better = ft < f
        x = np.where(better[:, None, None], trial, x)
        f = np.where(better, ft, f)
        g = np.where(better[:, None, None], gt, g)
        alpha = np.where(better, 1.5 * alpha, 0.5 * alpha)
    return x, f


def greedy_plan(state: PlanState, ctx: PlanContext, steps: int) -> np.ndarray:
    """The myopic reference plan: search's choice step after step for `steps` steps, with the
    estimate held fixed and the covariance propagated as in horizon_objective.
    -> x (M, steps, N) in [-1, 1], horizon's variables."""
    f = ctx.fleet
    half = np.minimum(f.max_turn, np.pi)
    s, psi, cov, xs = state.positions, state.headings, state.cov_prior, []
    for _ in range(steps):
        hd, _ = search_headings(PlanState(state.k, state.estimate, cov, s, psi), ctx)
        xs.append(np.clip(wrap_angle(hd - psi), -half, half) / half)
        psi, s = hd, motion.advance(s, hd, f.step_length)
        cov = criteria.predicted_posterior(cov, state.estimate, s, ctx.model) + ctx.process_cov
    return np.stack(xs, axis=1)


@register_planner("horizon", uses_criterion=True)
def horizon(state: PlanState, ctx: PlanContext) -> np.ndarray:
    """Receding horizon: plan the heading changes of the next H (`horizon`) steps, fly the first.

    Minimizes the criterion of the covariance after H steps (horizon_objective,
    constraints as penalties over the plan) with `iterations` descent steps,
    warm-started from the previous step's plan shifted by one step (the last
    step straight ahead); the cold start at the first step gets 4x the
    iterations from straight-ahead. The executed first step goes through
    motion.steer's exact feasibility rule here, so the simulation's steering
    keeps it. The plan is kept per run in ctx.memory.
    """
    opts = ctx.options
    m, n = state.headings.shape
    mem = ctx.memory.get("horizon")
    if mem is not None and mem["k"] == state.k - 1 and mem["x"].shape == (m, opts.horizon, n):
        x0 = np.concatenate([mem["x"][:, 1:], np.zeros((m, 1, n))], axis=1)
        iterations = opts.iterations
    else:
        x0 = np.zeros((m, opts.horizon, n))
        iterations = 4 * opts.iterations
    x, _ = horizon_plan(state, ctx, x0, iterations)
    ctx.memory["horizon"] = {"k": state.k, "x": x}
    desired = state.headings + x[:, 0] * np.minimum(ctx.fleet.max_turn, np.pi)
    out, _ = motion.steer(desired, state.headings, state.positions, state.estimate, ctx.fleet, ctx.constraints)
    return out
