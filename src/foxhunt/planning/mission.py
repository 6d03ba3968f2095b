"""Whole-mission planning: every UAV's heading sequence up to a target step, and the two
planners built on it, `clairvoyant` (told the truth: the limit) and `mission` (without it).

Variables: x (M, L, N) in [-1, 1], the heading changes Delta_l = x_l min(omega_max T, pi)
of the remaining steps l = 1..L (L = target step - k + 1, shrinking as the mission goes on),
as horizon's; motion.plan_rollout flies them (psi_l = psi_0 + sum_{j<=l} Delta_j, s_l = s_0 + sum_{j<=l} v T [cos psi_j, sin psi_j]).

Objective, for emitter hypotheses p_q (M, Q, 2) with weights w_q (Q,) summing to 1:
  F = sum_q w_q sum_l [c_l log J(P_l(p_q)) + a softplus(log(trace P_l(p_q) / rho^2))]
    + mu max(0, log(sum_q w_q trace P_d(p_q) / rho^2))^2
    + PENALTY_WEIGHT sum_{l,i} (max(0, -m_l^i) / v_i T)^2,
  P_l(p) = (P^-^-1 + sum_{j<=l} H_j(p)^T R^-1 H_j(p))^-1   (H at the hypothesis p),
with c_l = 1 at the target step plus path_weight / L at every step (the end's criterion and
the plan's average log criterion; the average also smooths the landscape the optimizer
sees), the optional localization term (a = localize_weight, rho = localize_radius: a cost
for every step before the emitter is localized), the localization deadline (the expected squared
error at step d below rho^2, a constraint as a quadratic penalty of weight mu = localize_penalty,
zero where it holds: it bends the plan only as far as the deadline needs; d from
localization_deadline), J the criterion and m the constraint
margins of every planned waypoint (planners._plan_penalty, the standoff around `center`).
With Q = 0 process noise the information adds up, so all L covariances come from one
cumulative sum; with process noise they are propagated step by step (P_{l+1}^- = P_l^+ + Q).

Gradient (tested against finite differences): with G_l = dF/dP_l (step_costs) and
S_l = P_l G_l P_l, the information added at step j enters every P_l with l >= j, so
dF/dY_j = -W_j, W_j = sum_{l>=j} S_l (with Q: the adjoint recursion of horizon_objective),
dF/ds_j = sum_q position_gradient(H_j(p_q), W_j) (criteria.position_gradient), and through
the motion (motion.plan_rollout_vjp, which horizon_objective uses too).

Optimizer: projected L-BFGS, batched over runs with every run on its own path
(projected_lbfgs); a fresh plan starts from several plans at once (multistart).
"""

from __future__ import annotations

import dataclasses
import hashlib
import pickle

import numpy as np
from scipy.special import expit

from foxhunt.linalg import cholesky2, eig2_max, inv2, posterior_covariance, sym2, trace, wrap_angle
from foxhunt.planning import criteria
from foxhunt.planning.motion import plan_rollout, plan_rollout_vjp, steer, steer_and_advance
from foxhunt.planning.planners import PREPARED, PlanState, _plan_penalty, gradient, register_planner


def _information(h: np.ndarray, r: np.ndarray) -> np.ndarray:
    """H^T R^-1 H per step; h (..., m, 2), r (m, m) or (..., m, m) -> (..., 2, 2)."""
    if h.shape[-2] == 1 and r.shape[-1] == 1:
        w = 1.0 / r[..., 0, 0]
        a, b = h[..., 0, 0], h[..., 0, 1]
        return sym2(w * a * a, w * a * b, w * b * b)
    return np.swapaxes(h, -1, -2) @ np.linalg.solve(np.broadcast_to(r, h.shape[:-2] + r.shape[-2:]), h)


def step_weights(steps: int, path_weight: float) -> np.ndarray:
    """c_l (L,) of the objective: 1 at the target step, plus path_weight / L at every step."""
    c = np.full(steps, path_weight / steps)
    c[-1] += 1.0
    return c


def step_costs(p: np.ndarray, c: np.ndarray, crit, localize: tuple[float, float] | None):
    """The per-step terms of the objective and their gradients: p (..., 2, 2) [m^2] the plan's
    covariances, c (...) their weights of log J; localize (weight, radius [m]) adds
    weight softplus(log(trace P / radius^2)) (about weight log(trace P / radius^2) while sqrt(trace P)
    is above radius, about 0 below it: each step before the emitter is localized costs).
    -> cost (...), d cost / dP (..., 2, 2)."""
    value, dj = crit(p)
    cost = c * np.log(value)
    grad = (c / value)[..., None, None] * dj
    if localize is not None:
        weight, radius = localize
        tr = trace(p)
        u = np.log(tr / radius**2)
        cost = cost + weight * np.logaddexp(0.0, u)
        grad = grad + (weight * expit(u) / tr)[..., None, None] * np.eye(2)
    return cost, grad


def deadline_costs(p: np.ndarray, weights: np.ndarray, radius: float, mu: float):
    """The localization deadline's term: mu max(0, log(T / radius^2))^2 with T = sum_q w_q trace P_q
    the expected squared error over the hypotheses, zero once sqrt(T) <= radius; p (M, Q, 2, 2) [m^2],
    weights (Q,). -> cost (M,), d cost / dP_q / w_q (M, Q, 2, 2) (the objective weights it by w_q)."""
    t = np.sum(trace(p) * weights, axis=-1)
    u = np.maximum(np.log(t / radius**2), 0.0)
    g = (2.0 * mu * u / t)[:, None, None, None] * np.eye(2)
    return mu * u * u, np.broadcast_to(g, p.shape)


def mission_objective(
    x: np.ndarray,
    s0: np.ndarray,
    psi0: np.ndarray,
    cov0: np.ndarray,
    points: np.ndarray,
    weights: np.ndarray,
    center: np.ndarray,
    ctx,
    path_weight: float = 0.0,
    localize: tuple[float, float] | None = None,
    localize_at: tuple[np.ndarray, float, float] | None = None,
    quadrature: bool = False,
):
    """F (M,) of the module doc and dF/dx (M, L, N) for the plan x (M, L, N).

    s0 (M, N, 2) [m], psi0 (M, N) [rad]: where the plan starts; cov0 (M, 2, 2) [m^2]: P^- of its
    first step; points (M, Q, 2) [m] with weights (Q,): the emitter hypotheses; center (M, 2) [m]:
    the standoff's centre; ctx: the planners' PlanContext (fleet, constraints, criterion, model, Q);
    path_weight: of the average log criterion over the plan's steps (step_weights); localize:
    (weight, radius [m]) of step_costs' localization term; quadrature: where the information adds
    up (no process noise) and every step's covariance counts, the steps beyond the first
    QUADRATURE_NEAR in blocks of QUADRATURE_BLOCK (quadrature_blocks): a block's information is
    its length times that of its middle step, its steps' terms are taken at the covariance of its
    last step, and the constraint penalty is taken at its middle step alone (F and dF/dx of that
    objective, exactly; the plain one for plans of at most QUADRATURE_NEAR steps, bit for bit).
    """
    fleet, model = ctx.fleet, ctx.model
    psi, cos, sin, s = plan_rollout(x, s0, psi0, fleet)
    crit = criteria.get_criterion(ctx.criterion)
    nq, steps = points.shape[1], x.shape[1]
    c = step_weights(steps, path_weight)
    at_mid = None  # the steps whose positions the information is taken at (None: every step)
    one = not ctx.process_cov.any() and path_weight == 0.0 and localize is None and localize_at is None
    if quadrature and not one and not ctx.process_cov.any():
        starts, lens = quadrature_blocks(steps)
        at_mid = starts + (lens - 1) // 2
        lin = model.linearize(points[:, :, None, :], s[:, None, at_mid])  # H (M, Q, B, m, 2)
        info = _information(lin.jac, lin.noise) * lens[:, None, None].astype(float)
        p = inv2(inv2(cov0)[:, None, None] + np.cumsum(info, axis=2))  # (M, Q, B, 2, 2): at each block's end
        loc = None if localize is None else (localize[0] * lens, localize[1])
        cost, grad = step_costs(p, np.add.reduceat(c, starts), crit, loc)
        if localize_at is not None:
            idx, radius, mu = localize_at
            runs = np.arange(len(idx))
            blk = np.searchsorted(starts + lens - 1, idx)  # the block that ends at or after the deadline
            dc, dg = deadline_costs(p[runs, :, blk], weights, radius, mu)
            cost[runs, :, blk] += dc[:, None]
            grad[runs, :, blk] += dg
        logj = np.sum(cost, axis=-1)
        src = criteria.sandwich2(p, weights[:, None, None, None] * grad)
        w = np.flip(np.cumsum(np.flip(src, axis=2), axis=2), axis=2) * lens[:, None, None].astype(float)
    else:
        lin = model.linearize(points[:, :, None, :], s[:, None])  # H (M, Q, L, m, 2)
    if at_mid is not None:
        pass
    elif one:  # one covariance counts
        p = inv2(inv2(cov0)[:, None] + np.sum(_information(lin.jac, lin.noise), axis=2))  # (M, Q, 2, 2)
        value, dj = crit(p)
        logj = np.log(value)
        w = criteria.sandwich2(p, weights[:, None, None] * dj / value[..., None, None])[:, :, None]  # every step's
    elif not ctx.process_cov.any():  # the information adds up: every step's covariance at once
        p = inv2(inv2(cov0)[:, None, None] + np.cumsum(_information(lin.jac, lin.noise), axis=2))  # (M, Q, L, 2, 2)
        cost, grad = step_costs(p, c, crit, localize)
        if localize_at is not None:
            idx, radius, mu = localize_at
            runs = np.arange(len(idx))
            dc, dg = deadline_costs(p[runs, :, idx], weights, radius, mu)  # (M,), (M, Q, 2, 2)
            cost[runs, :, idx] += dc[:, None]
            grad[runs, :, idx] += dg
        logj = np.sum(cost, axis=-1)
        src = criteria.sandwich2(p, weights[:, None, None, None] * grad)
        w = np.flip(np.cumsum(np.flip(src, axis=2), axis=2), axis=2)  # Y_l enters every P_j, j >= l
    else:  # P_{l+1}^- = P_l^+ + Q, step by step; the adjoint G_l = c_l J'_l / J_l + P_{l+1}^-^-1 W_{l+1} P_{l+1}^-^-1
        qn = ctx.process_cov
        r = np.broadcast_to(lin.noise, lin.jac.shape[:-2] + lin.noise.shape[-2:])
        p_minus = [np.broadcast_to(cov0[:, None], points.shape[:2] + (2, 2))]
        p_plus = []
        for ell in range(steps):
            p_plus.append(posterior_covariance(p_minus[-1], lin.jac[:, :, ell], r[:, :, ell]))
            p_minus.append(p_plus[-1] + qn)
        logj = np.zeros(points.shape[:2])
        w = np.empty(points.shape[:2] + (steps, 2, 2))
        carry = np.zeros(points.shape[:2] + (2, 2))
        at_steps, at_radius, at_mu = localize_at if localize_at is not None else (None, 0.0, 0.0)
        for ell in reversed(range(steps)):
            g = carry
            here = None if at_steps is None else at_steps == ell  # (M,) the runs whose deadline is step ell
            if c[ell] or localize is not None or (here is not None and np.any(here)):
                cost, grad = step_costs(p_plus[ell], np.full(points.shape[:2], c[ell]), crit, localize)
                if here is not None and np.any(here):
                    dc, dg = deadline_costs(p_plus[ell], weights, at_radius, at_mu)
                    cost = cost + np.where(here, dc, 0.0)[:, None]
                    grad = grad + np.where(here[:, None, None, None], dg, 0.0)
                logj = logj + cost
                g = g + weights[:, None, None] * grad
            w[:, :, ell] = criteria.sandwich2(p_plus[ell], g)
            if ell:
                p_inv = inv2(p_minus[ell])
                carry = p_inv @ w[:, :, ell] @ p_inv
    f = np.sum(
        logj * weights, axis=-1
    )  # not a matmul: BLAS would sum a run's terms in an order that depends on the batch
    ds = (
        np.sum(criteria.position_gradient(model, lin, w), axis=1)
        if nq > 1
        else criteria.position_gradient(model, lin, w)[:, 0]
    )
    if at_mid is None:
        pen, ds_pen, dpsi = _plan_penalty(s, psi, center, ctx)
        return f + pen, plan_rollout_vjp(ds + ds_pen, dpsi, cos, sin, fleet)
    # a block's information and constraint margins are its middle step's
    pen, ds_pen, dpsi_at = _plan_penalty(s[:, at_mid], psi[:, at_mid], center, ctx)
    ds_all, dpsi = np.zeros(s.shape), np.zeros(psi.shape)
    ds_all[:, at_mid] = ds + ds_pen
    dpsi[:, at_mid] = dpsi_at
    return f + pen, plan_rollout_vjp(ds_all, dpsi, cos, sin, fleet)


QUADRATURE_NEAR, QUADRATURE_BLOCK = 20, 5  # mission_objective's quadrature: steps alone, then blocks


def quadrature_blocks(steps: int) -> tuple[np.ndarray, np.ndarray]:
    """mission_objective's blocks of a plan of `steps` steps: the first QUADRATURE_NEAR steps each
    alone, then blocks of QUADRATURE_BLOCK (the last one what is left). -> starts (B,), lengths (B,)."""
    near = min(steps, QUADRATURE_NEAR)
    starts = np.concatenate([np.arange(near), np.arange(near, steps, QUADRATURE_BLOCK)])
    return starts, np.diff(np.append(starts, steps))


# --------------------------------------------------------------------------- the optimizers

ARMIJO = 1e-4  # sufficient decrease of a step
LBFGS_HISTORY = 8  # curvature pairs kept per run
FIRST_STEP = 0.1  # the first (gradient) step moves the largest variable by this [x units]


def projected_lbfgs(
    fun,
    x: np.ndarray,
    iterations: int,
    history: int = LBFGS_HISTORY,
    ftol: float = 0.0,
    subset=None,
    patience: int = 1,
):
    """Minimize fun over the box [-1, 1] per run, batched: projected L-BFGS.

    fun(x (M, L, N)) -> (F (M,), dF/dx (M, L, N)). The direction is the L-BFGS two-loop
    recursion over each run's last `history` steps, on the free variables (a variable at a
    bound whose gradient pushes it outward is held); the trial point is clipped to the box and
    kept if it decreases F enough (Armijo), else the run's step is quartered (and after a second
    refusal in a row its history cleared). A non-descent direction, or no curvature yet, falls
    back to the gradient scaled so that the largest variable moves FIRST_STEP. Every run keeps its own
    history and step, so run m follows the same path alone or in a batch. One evaluation per
    iteration.

    ftol > 0 stops a run once `patience` accepted steps in a row decrease its F by less than ftol each (converged
    for the caller's purpose); subset(rows) -> fun over those runs alone (the runs' objectives
    are independent), so a stopped run costs nothing more; without subset every run is
    evaluated and the stopped ones' trials discarded. ftol = 0: all `iterations`. -> x, F.
    """
    m = len(x)
    f, g = fun(x)
    x_out, f_out = np.array(x, dtype=float), np.array(f, dtype=float)  # where each run ends
    idx = np.arange(m)  # the runs still going: the rows of every array below
    s_hist = np.zeros((m, history, x[0].size))
    y_hist = np.zeros_like(s_hist)
    rho = np.zeros((m, history))  # 0 marks an empty slot
    t = np.ones(m)
    fresh = np.ones(m, dtype=bool)  # no curvature yet: a gradient step of bounded length
    small = np.zeros(m, dtype=np.int64)  # accepted steps in a row that lowered F by less than ftol
    for _ in range(iterations):
        k = len(idx)
        flat = (k, -1)
        gf = g.reshape(flat)
        held = ((x.reshape(flat) <= -1.0) & (gf > 0)) | ((x.reshape(flat) >= 1.0) & (gf < 0))
        q = np.where(held, 0.0, gf)
        alpha = np.zeros((k, history))
        for j in reversed(range(history)):  # newest last
            alpha[:, j] = rho[:, j] * np.sum(s_hist[:, j] * q, axis=1)
            q = q - alpha[:, j, None] * y_hist[:, j]
        sy, yy = 1.0 / np.where(rho[:, -1] > 0, rho[:, -1], 1.0), np.sum(y_hist[:, -1] ** 2, axis=1)
        gamma = np.where(rho[:, -1] > 0, sy / np.where(yy > 0, yy, 1.0), 1.0)
        r = gamma[:, None] * q
        for j in range(history):
            beta = rho[:, j] * np.sum(y_hist[:, j] * r, axis=1)
            r = r + (alpha[:, j] - beta)[:, None] * s_hist[:, j]
        d = np.where(held, 0.0, -r)
        gmax = np.max(np.abs(np.where(held, 0.0, gf)), axis=1)
        descent = np.sum(d * gf, axis=1) < 0
        steepest = fresh | ~descent
        d = np.where(
            steepest[:, None], -np.where(held, 0.0, gf) * (FIRST_STEP / np.where(gmax > 0, gmax, 1.0))[:, None], d
        )
        trial = np.clip(x + (t[:, None] * d).reshape(x.shape), -1.0, 1.0)
        if k == m:
            ft, gt = fun(trial)
        elif subset is not None:
            ft, gt = subset(idx)(trial)
        else:  # every run evaluated, the stopped ones where they ended
            everyone = x_out.copy()
            everyone[idx] = trial
            ft, gt = (a[idx] for a in fun(everyone))
        dx = (trial - x).reshape(flat)
        ok = np.isfinite(ft) & (ft <= f + ARMIJO * np.sum(gf * dx, axis=1))
        dy = (gt - g).reshape(flat)
        curv = np.sum(dx * dy, axis=1)
        store = ok & (curv > 1e-12 * np.sum(dx * dx, axis=1))
        if store.any():  # the stored runs' histories move up by one, the new pair last
            s_hist[store] = np.concatenate([s_hist[store, 1:], dx[store, None]], axis=1)
            y_hist[store] = np.concatenate([y_hist[store, 1:], dy[store, None]], axis=1)
            rho[store] = np.concatenate([rho[store, 1:], 1.0 / curv[store, None]], axis=1)
        fresh = np.where(ok, fresh & ~store, fresh)
        # a refused step: shorter next time, and the curvature that proposed it forgotten
        t = np.where(ok, 1.0, 0.25 * t)
        rho = np.where((~ok)[:, None] & (t < 0.2)[:, None], 0.0, rho)
        fresh = fresh | (~ok & (t < 0.2))
        x = np.where(ok[:, None, None], trial, x)
        f_before, f = f, np.where(ok, ft, f)
        g = np.where(ok[:, None, None], gt, g)
        if ftol > 0:
            small = np.where(ok, np.where(f_before - ft < ftol, small + 1, 0), small)
            stop = small >= patience
            if stop.any():  # those runs are done: out of every array
                x_out[idx[stop]], f_out[idx[stop]] = x[stop], f[stop]
                go = ~stop
                idx, x, f, g, t, fresh, small = idx[go], x[go], f[go], g[go], t[go], fresh[go], small[go]
                s_hist, y_hist, rho = s_hist[go], y_hist[go], rho[go]
                if not len(idx):
                    break
    x_out[idx], f_out[idx] = x, f
    return x_out, f_out


def blocked(fun, block: int, steps: int):
    """fun over plans whose heading change is constant over blocks of `block` steps: z (M, B, N)
    -> fun(x) with x_l = z_{l // block}, and dF/dz (the block sums of dF/dx)."""
    owner = np.arange(steps) // block

    def fz(z):
        f, g = fun(z[:, owner])
        gz = np.zeros(z.shape)
        np.add.at(gz, (slice(None), owner), g)  # type: ignore[arg-type]  # numpy stubs take no slice in the tuple
        return f, gz

    return fz


def multistart(objective, starts: np.ndarray, stages, iterations: int) -> np.ndarray:
    """One run's best plan from several starts: projected_lbfgs on all starts (S, L, N) at once
    through each sequence of path weights in stages (objective(path_weight, S) -> fun over S
    copies of the run); for each weight first COARSE_ITERATIONS on plans constant over blocks
    of COARSE_BLOCK steps (the shape of the path: which way round, how far out, converges in
    far fewer iterations), then `iterations` on the full plan. The plan with the lowest value
    of the objective that counts (every sequence's last weight, the same for all). -> (L, N)."""
    steps = starts.shape[1]
    plans, values = [], []
    for weights in stages:
        x = starts
        for pw in weights:
            fun = objective(pw, len(starts))
            z, _ = projected_lbfgs(blocked(fun, COARSE_BLOCK, steps), x[:, ::COARSE_BLOCK], COARSE_ITERATIONS)
            x, f = projected_lbfgs(fun, z[:, np.arange(steps) // COARSE_BLOCK], iterations)
        plans.append(x)
        values.append(f)
    plans_a, values_a = np.concatenate(plans), np.concatenate(values)
    return plans_a[np.argmin(np.where(np.isfinite(values_a), values_a, np.inf))]


# --------------------------------------------------------------------------- the planners

# projected L-BFGS iterations of a cold start, per start and path weight: clairvoyant's is the
# limit, computed once per study; mission's first step stays within a real-time step (~0.1 s)
CLAIRVOYANT_COLD_ITERATIONS = 1000
MISSION_COLD_ITERATIONS = 100
# mission's iterations per step, refining the plan of the step before, are this many times [planner]
# iterations: its plan keeps improving through the mission (three_tight, 8 runs: 8 iterations stalled at
# 3x the limit, 16 reached 1.5x, 24 1.2x; tight 10-15 % lower, default unchanged)
MISSION_ITERATION_FACTOR = 3
# mission's refinement of a run stops when accepted steps lower its objective (log criterion units) by
# less than this: on a re-plan the shifted plan is mostly still optimal, and the rest of the
# iterations bought nothing (default-D, 10 runs: final bound 0.4942 m with all 24 iterations, 0.4912 m
# at 1e-4 in a fifth of the evaluations; tight-A 0.7048 m and 0.7080 m; 1e-3 stopped tight-A too early: 0.96 m)
# ... once MISSION_PATIENCE accepted steps in a row did so: stopping at the first such step stalled
# three_tight-D (10 runs: 1.31 m against main's 0.511 m; 0.507 m with all 24 iterations, 0.510 m at 3)
MISSION_FTOL = 1e-4
MISSION_PATIENCE = 3
# mission plans with these criteria on the exact objective with every iteration: E (the largest
# eigenvalue, not smooth where two eigenvalues cross) ended default-E at 1.11x main's final bound with
# the quadrature and the early stop (50 runs; 10 runs: 1.18x with the quadrature alone, 1.39x with the
# early stop alone, 1.000x with neither)
EXACT_CRITERIA = ("E",)
COARSE_BLOCK, COARSE_ITERATIONS = 10, 200  # multistart's first stage: plans constant over 10-step blocks
# clairvoyant's cold start: from each start straight to the end criterion, and through the
# path-weighted objective first (its landscape leads past local optima of the end criterion alone)
CLAIRVOYANT_STAGES = ((0.0,), (1.0, 0.0), (3.0, 0.0))
HEDGE_FRACTION = 0.01  # mission: hedge over hypotheses while the posterior's largest std exceeds this share of the nearest UAV's distance
PLAN_TOLERANCE = 1e-9  # [rad] a heading this close to the planned one is on the plan
# mission plans and steers its waypoints this share of a step inside the constraints that move
# (the standoff around the estimate) or hold only pairwise (separations): a step on their
# boundary has no feasible successor once the estimate moves by a metre (tight: 1-22 infeasible
# run-steps in 100 runs without it)
PLAN_CLEARANCE_STEPS = 0.25
UNSCENTED_KAPPA = 1.0  # hypotheses at the mean and mean +- sqrt((2 + kappa) lambda_i) v_i


def target_step(k: int, ctx) -> int:
    """The step whose covariance counts when planning step k: the deadline's (`[planner]
    deadline` [s]) until it has passed, then the mission's last, K; past K (`plan` goes on
    as long as the flight does) the step being planned itself."""
    deadline = ctx.options.deadline
    if deadline is not None:
        t_step = round(deadline / ctx.fleet.dt)
        if k <= t_step < ctx.steps:
            return t_step
    return max(ctx.steps, k)


def hypotheses(mean: np.ndarray, cov: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Where the emitter may be: the unscented points of N(mean, cov), mean (M, 2) [m], cov (M, 2, 2)
    [m^2] -> points (M, 5, 2) [m] and weights (5,) (kappa / (2 + kappa) at the mean, 1 / (2 (2 + kappa))
    at mean +- sqrt(2 + kappa) L e_i with L the Cholesky factor); they reproduce the mean and
    the covariance of the posterior."""
    lower = np.sqrt(2.0 + UNSCENTED_KAPPA) * cholesky2(cov)
    cols = np.swapaxes(lower, -1, -2)  # (M, 2, 2): the columns of L as rows
    points = np.concatenate([mean[:, None], mean[:, None] + cols, mean[:, None] - cols], axis=1)
    side = 1.0 / (2.0 * (2.0 + UNSCENTED_KAPPA))
    return points, np.array([UNSCENTED_KAPPA / (2.0 + UNSCENTED_KAPPA)] + [side] * 4)


def cold_starts(steps: int, n: int) -> np.ndarray:
    """Where a fresh plan starts, (3, steps, n): straight ahead, and every UAV turning at half
    its rate, all left or all right."""
    return np.stack([np.zeros((steps, n)), np.full((steps, n), 0.5), np.full((steps, n), -0.5)])


def _cold_key(name, ctx, path_weight, stages, steps, arrays) -> str:
    """What a cold-start plan depends on, as a digest: the planner and its settings, the
    fleet, constraints and measurement model, and the run's own state (arrays)."""
    fixed = (name, ctx.criterion, path_weight, stages, steps, ctx.process_cov, ctx.fleet, ctx.constraints, ctx.model)
    return hashlib.sha256(pickle.dumps(fixed) + b"".join(np.ascontiguousarray(a).tobytes() for a in arrays)).hexdigest()


_COLD_PLANS: dict[str, np.ndarray] = {}  # cold-start plans by _cold_key: a study's chunks start alike
_COLD_PLANS_KEPT = 64


def _cold_plan(objective, key: str, steps: int, n: int, stages, iterations: int) -> np.ndarray:
    """multistart's plan from cold_starts through stages, remembered by key (the same inputs
    give the same plan, so a Monte Carlo study's chunks pay for it once)."""
    plan = _COLD_PLANS.get(key)
    if plan is None:
        plan = multistart(objective, cold_starts(steps, n), stages, iterations)
        if len(_COLD_PLANS) >= _COLD_PLANS_KEPT:
            _COLD_PLANS.pop(next(iter(_COLD_PLANS)))
        _COLD_PLANS[key] = plan
    return plan


def plan_headings(
    name: str,
    state,
    ctx,
    groups,
    center: np.ndarray,
    path_weight: float = 0.0,
    localize: tuple[float, float] | None = None,
    stages: tuple[tuple[float, ...], ...] | None = None,
    refine_on_plan: bool = True,
    cold_iterations: int = 0,
    *,
    iterations: int,
    localize_at: tuple[np.ndarray, float, float] | None = None,
    ftol: float = 0.0,
    quadrature: bool = False,
) -> np.ndarray:
    """Desired headings (M, N) [rad] for step k: the first step of the plan to the target step.

    groups: [(rows (R,) int, points (R, Q, 2) [m], weights (Q,))], the emitter hypotheses of
    the runs in rows (the groups partition the runs; each group is optimized on its own, so
    a run's plan does not depend on the others'); center (M, 2) [m]: the standoff's centre.
    Warm (the plan of step k - 1 kept in ctx.memory[name]): the plan shifted by one step (a step
    straight ahead appended when the target moved on), refined by `iterations` steps of
    projected_lbfgs (unless refine_on_plan is False and the UAVs are where the plan put them:
    then the rest of an optimal plan is still optimal). Cold (first step, or the memory lost):
    multistart from cold_starts through `stages` of path weights, once per distinct run state
    (in a Monte Carlo study every run starts alike, so once), the best plan kept.
    localize_at (deadline steps (M,), radius [m], mu): the localization deadline's term, in
    the refinements only: the multistart (and the refinement of a prepared plan, made the same
    way) chooses the plan's shape for the end alone, and the deadline then bends it (in a trial
    with the term in the multistart too and a deadline of 35-52 s, default-D's first plan changed
    basin: the end's bound 2.6x).
    """
    m, n = state.headings.shape
    steps = target_step(state.k, ctx) - state.k + 1
    stages = stages or ((path_weight,),)
    half = np.minimum(ctx.fleet.max_turn, np.pi)

    def objective(rows, pts, w, pw=path_weight, cold=False):
        at = None
        if localize_at is not None and not cold:  # the multistart picks the plan's shape for the end alone
            at = (np.clip(localize_at[0][rows] - state.k, 0, steps - 1), localize_at[1], localize_at[2])

        def fun(x):
            return mission_objective(
                x,
                state.positions[rows],
                state.headings[rows],
                state.cov_prior[rows],
                pts,
                w,
                center[rows],
                ctx,
                pw,
                localize,
                at,
                quadrature,
            )

        return fun

    mem = ctx.memory.get(name)
    x = np.empty((m, steps, n))
    if mem is not None and mem["k"] == state.k - 1 and len(mem["x"]) == m:
        prev = mem["x"][:, 1:]
        x[:] = np.concatenate([prev, np.zeros((m, steps - prev.shape[1], n))], axis=1)[:, :steps]
        on_plan = np.all(np.abs(wrap_angle(state.headings - mem["headings"])) <= PLAN_TOLERANCE, axis=1)
        for rows, pts, w in groups:
            todo = rows if refine_on_plan else rows[~on_plan[rows]]
            if todo.size:
                sel = np.searchsorted(rows, todo) if not refine_on_plan else slice(None)
                p_sel = pts[sel]
                x[todo] = projected_lbfgs(
                    objective(todo, p_sel, w),
                    x[todo],
                    iterations,
                    ftol=ftol,
                    patience=MISSION_PATIENCE,
                    subset=lambda i, todo=todo, p_sel=p_sel, w=w: objective(todo[i], p_sel[i], w),
                )[0]
    else:
        # A plan made before the first observation (PlanEngine._prepare: from the scenario's start)
        # is refined like a warm one where the multistart's cache has nothing for this state.
        prepared = ctx.memory.pop(PREPARED + name, None)
        for rows, pts, w in groups:
            for j, run in enumerate(rows):
                arrays = (state.positions[run], state.headings[run], state.cov_prior[run], pts[j], w, center[run])
                key = _cold_key(name, ctx, (path_weight, localize, cold_iterations), stages, steps, arrays)
                if key not in _COLD_PLANS and prepared is not None and prepared.shape == x.shape:
                    x[run] = projected_lbfgs(
                        objective([run], pts[j : j + 1], w, cold=True), prepared[run : run + 1], iterations
                    )[0][0]
                    continue
                x[run] = _cold_plan(
                    lambda pw, s, run=run, p=pts[j : j + 1], w=w: objective(
                        [run] * s, p.repeat(s, 0), w, pw, cold=True
                    ),
                    key,
                    steps,
                    n,
                    stages,
                    cold_iterations,
                )
    desired = state.headings + x[:, 0] * half
    ctx.memory[name] = {"k": state.k, "x": x, "headings": desired}
    return desired


@register_planner("clairvoyant", uses_criterion=True, told_truth=True)
def clairvoyant(state, ctx) -> np.ndarray:
    """The limit, not a recommendation: told the true emitter position, plans every UAV's
    heading sequence over the whole mission for the criterion of the covariance at its end
    (the bound's: H at the truth, no path weight), the standoff around the truth while planning.

    Whole-mission multistart at the first step (CLAIRVOYANT_STAGES); afterwards the plan is
    refined only for runs the steering took off it (it keeps the standoff around the
    estimate, as for every planner).
    """
    if ctx.truth is None:
        raise ValueError("clairvoyant is told the true emitter position: it exists only in simulation")
    rows = np.arange(len(ctx.truth))
    return plan_headings(
        "clairvoyant",
        state,
        ctx,
        [(rows, ctx.truth[:, None, :], np.ones(1))],
        ctx.truth,
        stages=CLAIRVOYANT_STAGES,
        refine_on_plan=False,
        cold_iterations=CLAIRVOYANT_COLD_ITERATIONS,
        iterations=ctx.options.iterations,
    )


@register_planner("mission", uses_criterion=True)
def mission(state, ctx) -> np.ndarray:
    """Plans for the end of the mission (or the `[planner] deadline`) without the truth: the
    module doc's objective with path_weight, over the remaining steps (shrinking horizon),
    re-planned every step from the last plan. While the posterior is wide against the
    distance to the UAVs (its largest std above HEDGE_FRACTION of the nearest UAV's
    distance) the criterion is the expectation over the unscented points of the posterior
    (hypotheses), after that at the estimate alone. With the localization deadline (default: the
    step by which the paper's planner would localize, localization_deadline) the plan also gets
    the expected error below `localize_radius` by then: the end's plan, bent as far as that needs."""
    points, weights = hypotheses(state.estimate, state.cov_prior)
    spread = np.sqrt(eig2_max(state.cov_prior)[0])
    near = np.min(np.linalg.norm(state.positions - state.estimate[:, None], axis=-1), axis=1)
    wide = spread > HEDGE_FRACTION * near
    groups = [
        (np.flatnonzero(wide), points[wide], weights),
        (np.flatnonzero(~wide), state.estimate[~wide, None], np.ones(1)),
    ]
    return mission_headings("mission", state, ctx, [g for g in groups if g[0].size], state.estimate)


def mission_headings(name: str, state, ctx, groups, center: np.ndarray) -> np.ndarray:
    """mission's step for the hypotheses `groups` and the plan's standoff around `center` (M, 2) [m]
    (plan_headings' arguments): the plan with the room of PLAN_CLEARANCE_STEPS to the moving
    constraints and MISSION_ITERATION_FACTOR x [planner] iterations per step, its first step
    steered onto that room; the quadrature and the early stop (MISSION_FTOL) except for the
    criteria in EXACT_CRITERIA. -> desired headings (M, N) [rad]."""
    opts = ctx.options
    exact = ctx.criterion in EXACT_CRITERIA
    localize = (opts.localize_weight, opts.localize_radius) if opts.localize_weight > 0 else None
    localize_at = localization_deadline(name, state, ctx)
    clearance = PLAN_CLEARANCE_STEPS * float(np.min(ctx.fleet.step_length))
    room = ctx.constraints.inflated(clearance)
    desired = plan_headings(
        name,
        state,
        dataclasses.replace(ctx, constraints=room),  # the same memory dict
        groups,
        center,
        opts.path_weight,
        localize,
        cold_iterations=MISSION_COLD_ITERATIONS,
        iterations=MISSION_ITERATION_FACTOR * opts.iterations,
        localize_at=localize_at,
        ftol=0.0 if exact else MISSION_FTOL,
        quadrature=not exact,
    )
    # The step itself with that room where the turn arc allows it (the steering then keeps it
    # as it is): the plan's constraints are penalties, and a step on the boundary of the standoff
    # is lost when the estimate moves by a metre.
    return steer(desired, state.headings, state.positions, state.estimate, ctx.fleet, room)[0]


DEADLINE = "deadline:"  # ctx.memory[DEADLINE + name]: the localization deadline's start state, steps and rollout
# Gradient steps of the deadline's rollout per planning step after the first (about 0.3 ms each for
# one run). A whole rollout every step (to gradient's localization: 54 steps on default, 104 on
# long) cost up to 30 ms and put 9-12 of long's 601 answers over 100 ms. Where the rollout ends
# within a slice it is the whole rollout of that step; else it completes a step or two later, with
# the posterior of the step it started (slices of 12 made default's deadline jumpier, and its end
# worse: 0.61 m against 0.46-0.50 m on 4 runs).
ROLLOUT_SLICE = 64
# A run's deadline rollout starts again at most every this many steps (the deadline of its last one
# kept meanwhile): a rollout every step was 24 % of mission's time on default-D (cProfile, M = 50).
ROLLOUT_EVERY = 5


def localization_deadline(name: str, state, ctx) -> tuple[np.ndarray, float, float] | None:
    """The localization deadline of mission's objective: (steps (M,) int, radius [m], penalty mu),
    or None with `[planner] localize_penalty` 0.

    The step is `[planner] localize_deadline` [s] where given; else the step after which the paper's
    planner would have the expected squared error below radius^2 had it flown this mission from
    its start (a rollout of gradient from the first step's state, with the emitter hypotheses of
    the posterior when the rollout starts: greedy_localization_step), re-estimated until it has
    passed: the first guess, from the prior, is off by as much as the prior mean is, and it
    converges as the posterior does. The first rollout runs whole; after that each step advances
    every run's rollout by ROLLOUT_SLICE steps, and a run whose rollout completed starts the next
    from its current posterior (each run on its own: the same whatever its batch).
    """
    opts = ctx.options
    if opts.localize_penalty == 0.0:
        return None
    m, radius = len(state.estimate), opts.localize_radius
    if opts.localize_deadline is not None:
        return np.full(m, round(opts.localize_deadline / ctx.fleet.dt)), radius, opts.localize_penalty
    mem = ctx.memory.get(DEADLINE + name)
    if mem is None or len(mem["steps"]) != m:
        roll = _start_rollout(state, state, radius, ctx)
        _advance_rollout(roll, ctx, radius, None)
        mem = ctx.memory[DEADLINE + name] = {"start": state, "steps": roll["out"].copy(), "roll": None}
        return mem["steps"], radius, opts.localize_penalty
    ahead = state.k <= mem["steps"]  # a passed deadline stays
    roll = mem["roll"]
    if roll is None:
        roll = mem["roll"] = _start_rollout(mem["start"], state, radius, ctx)
        roll["began"] = np.full(m, state.k)
    else:  # a run's next rollout starts ROLLOUT_EVERY steps after its last began, once that one is done
        again = np.flatnonzero(roll["done"] & ahead & (state.k - roll["began"] >= ROLLOUT_EVERY))
        if again.size:
            fresh = _start_rollout(_state_rows(mem["start"], again), _state_rows(state, again), radius, ctx)
            fresh["began"] = np.full(again.size, state.k)
            _put_rows(roll, again, fresh)
    going = np.flatnonzero(~roll["done"] & ahead)  # only these advance (the others' arrays stay as they are)
    if going.size:
        sub = _take_rows(roll, going)
        _advance_rollout(sub, ctx, radius, ROLLOUT_SLICE)
        _put_rows(roll, going, sub)
        mem["steps"] = mem["steps"].copy()  # an array returned before stays as it was
        mem["steps"][going[sub["done"]]] = sub["out"][sub["done"]]
    return mem["steps"], radius, opts.localize_penalty


def _state_rows(state, rows: np.ndarray):
    """The PlanState of the runs in rows."""
    return dataclasses.replace(
        state,
        estimate=state.estimate[rows],
        cov_prior=state.cov_prior[rows],
        positions=state.positions[rows],
        headings=state.headings[rows],
    )


def _take_rows(roll: dict, rows: np.ndarray) -> dict:
    """The rollout of the runs in rows (every array's rows; the scalars as they are)."""
    return {key: val[rows] if isinstance(val, np.ndarray) else val for key, val in roll.items()}


def _put_rows(roll: dict, rows: np.ndarray, sub: dict) -> None:
    """Write the rollout sub of the runs in rows back into roll, in place."""
    for key, val in sub.items():
        if isinstance(val, np.ndarray):
            roll[key][rows] = val


def _start_rollout(
    start, now, radius: float, ctx, points: np.ndarray | None = None, weights: np.ndarray | None = None
) -> dict:
    """A rollout of greedy_localization_step from `start`'s positions, headings and covariance with
    `now`'s estimate and hypotheses points (M, Q, 2) [m], weights (Q,) (default: the unscented points
    of `now`'s posterior); every array batched over the runs."""
    if points is None:
        points, weights = hypotheses(now.estimate, now.cov_prior)
    assert weights is not None, "points need their weights"
    info = np.broadcast_to(inv2(start.cov_prior)[:, None], points.shape[:2] + (2, 2)).copy()
    found = np.sum(trace(inv2(info)) * weights, -1) <= radius**2
    m = len(now.estimate)
    return {
        "k0": start.k,
        "s": start.positions.copy(),
        "psi": start.headings.copy(),
        "cov": start.cov_prior.copy(),
        "est": now.estimate.copy(),
        "points": points,
        "weights": np.broadcast_to(weights, (m, len(weights))).copy(),
        "info": info,
        "j": np.zeros(m, dtype=np.int64),
        "done": found,
        "out": np.where(found, start.k, max(ctx.steps, start.k)),
    }


def _advance_rollout(roll: dict, ctx, radius: float, iterations: int | None) -> None:
    """Up to `iterations` (None: until every run is done) more steps of the runs' rollouts, in place:
    gradient's headings at the rollout's estimate and covariance, steered as every planner's step;
    a run is done once sum_q w_q trace P_q <= radius^2 (out = the step) or at the mission's end."""
    last = max(ctx.steps - roll["k0"] + 1, 0)
    count = 0
    while not np.all(roll["done"]) and (iterations is None or count < iterations):
        count += 1
        go = ~roll["done"]
        est, cov = roll["est"], roll["cov"]
        hd = gradient(PlanState(roll["k0"], est, cov, roll["s"], roll["psi"]), ctx)
        psi, s, _ = steer_and_advance(hd, roll["psi"], roll["s"], est, ctx.fleet, ctx.constraints)
        cov = criteria.predicted_posterior(cov, est, s, ctx.model) + ctx.process_cov
        lin = ctx.model.linearize(roll["points"], s[:, None])
        info = roll["info"] + _information(lin.jac, lin.noise)
        crossed = np.sum(trace(inv2(info)) * roll["weights"], -1) <= radius**2
        roll["out"] = np.where(go & crossed, roll["k0"] + roll["j"], roll["out"])
        roll["j"] = np.where(go, roll["j"] + 1, roll["j"])
        roll["done"] = roll["done"] | (go & (crossed | (roll["j"] >= last)))
        roll["psi"], roll["s"] = np.where(go[:, None], psi, roll["psi"]), np.where(go[:, None, None], s, roll["s"])
        roll["cov"] = np.where(go[:, None, None], cov, roll["cov"])
        roll["info"] = np.where(go[:, None, None, None], info, roll["info"])


def greedy_localization_step(
    state, ctx, radius: float, points: np.ndarray | None = None, weights: np.ndarray | None = None
) -> np.ndarray:
    """The step (M,) int after which the paper's planner is predicted to have the expected squared
    error sum_q w_q trace P_q <= radius^2 [m^2], flying from `state`: gradient's headings at the
    estimate (held fixed) and its covariance, steered as every planner's step, and P_q the covariance
    with H at hypothesis q (points (M, Q, 2) [m], weights (Q,); default the posterior's unscented
    points); ctx.steps where that is not within the mission."""
    roll = _start_rollout(state, state, radius, ctx, points, weights)
    _advance_rollout(roll, ctx, radius, None)
    return roll["out"]
