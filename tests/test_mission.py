"""The whole-mission planners: the objective against finite differences and an
independent covariance recursion, the optimizer against known optima, and clairvoyant and
mission in the closed loop (the limit, feasibility, batch independence, the real-time refusal)."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
from scipy.optimize import minimize

from foxhunt.apps import cli
from foxhunt.flight.plan_engine import Observation, PlanEngine
from foxhunt.linalg import det2, posterior_covariance, trace
from foxhunt.planning import mission, motion
from foxhunt.planning.planners import PlanState
from foxhunt.scenario import ScenarioError, load_scenario, validate_scenario
from foxhunt.scenario_to_problem import problem_from_scenario
from foxhunt.sim import Problem, add_efficiency, plan_context, simulate, study_row


def problem(name: str = "default", duration: float | None = None, **planner) -> Problem:
    sc = load_scenario(name)
    upd: dict = {}
    if duration is not None:
        upd["duration"] = duration
    if planner:
        upd["planner"] = planner
    return problem_from_scenario(sc.with_overrides(**upd) if upd else sc)


def setup(name, m=2, steps=12, criterion="D", seed=1, process_noise=0.0):
    pb = problem(name)
    w = pb.world
    rng = np.random.default_rng(seed)
    n = w.n_uav
    ctx = dataclasses.replace(
        plan_context(pb, criterion, np.broadcast_to(w.headings0, (m, n))), process_cov=process_noise * np.eye(2)
    )
    x = rng.uniform(-1, 1, (m, steps, n))
    s0 = np.broadcast_to(w.positions0, (m, n, 2)).copy()
    psi0 = np.broadcast_to(w.headings0, (m, n)).copy()
    cov0 = np.broadcast_to(pb.estimation.prior_cov, (m, 2, 2)) * 0.01
    assert w.truth is not None
    points = w.truth + rng.normal(0.0, 800.0, (m, 3, 2))
    weights = np.array([0.5, 0.3, 0.2])
    center = np.broadcast_to(pb.estimation.prior_mean, (m, 2)).copy()
    return ctx, x, s0, psi0, cov0, points, weights, center


def numerical_gradient(fun, x, eps=1e-6):
    g = np.zeros_like(x)
    for idx in np.ndindex(x.shape):
        xp, xm = x.copy(), x.copy()
        xp[idx] += eps
        xm[idx] -= eps
        g[idx] = (fun(xp)[idx[0]] - fun(xm)[idx[0]]) / (2 * eps)
    return g


@pytest.mark.parametrize("name", ["default", "tight", "three_uav"])
@pytest.mark.parametrize("process_noise", [0.0, 3.0])
@pytest.mark.parametrize(
    "terms",
    [(0.0, None, None), (1.0, None, None), (1.0, (0.3, 50.0), None), (0.0, None, (np.array([3, 7]), 10.0, 10.0))],
)
@pytest.mark.parametrize("criterion", ["D", "A"])
def test_objective_gradient_matches_finite_differences(name, process_noise, terms, criterion):
    ctx, x, s0, psi0, cov0, points, weights, center = setup(name, criterion=criterion, process_noise=process_noise)
    path_weight, localize, at = terms

    def value(v):
        return mission.mission_objective(v, s0, psi0, cov0, points, weights, center, ctx, path_weight, localize, at)[0]

    f, g = mission.mission_objective(x, s0, psi0, cov0, points, weights, center, ctx, path_weight, localize, at)
    if at is not None:  # the deadline's term is active here (else this tests nothing of it)
        assert np.all(
            f > mission.mission_objective(x, s0, psi0, cov0, points, weights, center, ctx, path_weight, localize)[0]
        )
    num = numerical_gradient(value, x)
    assert np.max(np.abs(g - num)) <= 1e-4 * np.max(np.abs(num)) + 1e-7  # central differences, eps 1e-6


@pytest.mark.parametrize("name", ["default", "tight", "three_uav"])
@pytest.mark.parametrize(
    "terms", [(1.0, None, None), (1.0, (0.3, 50.0), None), (1.0, None, (np.array([3, 27]), 10.0, 10.0))]
)
def test_quadrature_objective_gradient_matches_finite_differences(name, terms):
    """mission's quadrature (33 steps: 20 alone, then blocks of 5, 5, 3): its gradient is that of its
    value, with the constraint penalty (tight: zones and separations) and a deadline inside a block."""
    ctx, x, s0, psi0, cov0, points, weights, center = setup(name, steps=33)
    path_weight, localize, at = terms

    def fun(v):
        return mission.mission_objective(
            v, s0, psi0, cov0, points, weights, center, ctx, path_weight, localize, at, quadrature=True
        )

    f, g = fun(x)
    num = numerical_gradient(lambda v: fun(v)[0], x)
    assert np.max(np.abs(g - num)) <= 1e-4 * np.max(np.abs(num)) + 1e-7
    plain = mission.mission_objective(x, s0, psi0, cov0, points, weights, center, ctx, path_weight, localize, at)[0]
    assert not np.array_equal(f, plain)  # the blocks do change it


def test_quadrature_is_the_block_sum_of_the_information_and_plain_for_short_plans():
    """The quadrature's value against a loop over its blocks (P_b from the information of each
    block's middle step times its length, the block's step weights at P_b); for plans of at most
    QUADRATURE_NEAR steps it is the plain objective, bit for bit."""
    ctx, x, s0, psi0, cov0, points, _, center = setup("default", m=1, steps=47)
    ctx = dataclasses.replace(ctx, constraints=type(ctx.constraints)())
    f, _ = mission.mission_objective(x, s0, psi0, cov0, points[:, :1], np.ones(1), center, ctx, 1.0, quadrature=True)
    starts, lens = mission.quadrature_blocks(47)
    assert starts.tolist() == list(range(20)) + [20, 25, 30, 35, 40, 45] and lens.sum() == 47
    s = motion.plan_rollout(x, s0, psi0, ctx.fleet)[3]
    c = mission.step_weights(47, 1.0)
    info, ref = np.linalg.inv(cov0[0]), 0.0
    for a, n in zip(starts, lens, strict=True):
        lin = ctx.model.linearize(points[0, :1], s[:, a + (n - 1) // 2])
        info = info + n * lin.jac[0].T @ np.linalg.solve(lin.noise, lin.jac[0])
        ref += np.sum(c[a : a + n]) * np.log(1.0 / np.linalg.det(info))
    assert f[0] == pytest.approx(ref, rel=1e-10)
    for name in ("default", "tight"):
        ctx, x, s0, psi0, cov0, points, weights, center = setup(name, steps=mission.QUADRATURE_NEAR)
        for pw, loc, at in ((1.0, None, None), (1.0, (0.3, 50.0), (np.array([3, 7]), 10.0, 10.0))):
            a = mission.mission_objective(x, s0, psi0, cov0, points, weights, center, ctx, pw, loc, at)
            b = mission.mission_objective(x, s0, psi0, cov0, points, weights, center, ctx, pw, loc, at, True)
            assert np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1])


def test_mission_uses_the_quadrature_and_the_early_stop_except_with_e(monkeypatch):
    """mission: the quadrature and (in the refinements) ftol with D and A; with E (EXACT_CRITERIA)
    the exact objective and every iteration."""
    seen: list = []
    real_objective, real_lbfgs = mission.mission_objective, mission.projected_lbfgs

    def objective(*args, **kwargs):
        seen.append(("quadrature", args[11] if len(args) > 11 else kwargs.get("quadrature", False)))
        return real_objective(*args, **kwargs)

    def lbfgs(*args, **kwargs):
        seen.append(("ftol", kwargs.get("ftol", 0.0)))
        return real_lbfgs(*args, **kwargs)

    monkeypatch.setattr(mission, "mission_objective", objective)
    monkeypatch.setattr(mission, "projected_lbfgs", lbfgs)
    pb = problem("default", duration=30.0)
    for crit in ("D", "A", "E"):
        simulate(pb, "mission", crit, range(2))
        quad = {v for k, v in seen if k == "quadrature"}
        ftol = {v for k, v in seen if k == "ftol"}
        if crit == "E":
            assert quad == {False} and ftol == {0.0}
        else:  # the multistart runs all its iterations, the refinements stop early
            assert quad == {True} and ftol == {0.0, mission.MISSION_FTOL}
        seen.clear()


def test_objective_value_is_the_criterion_of_the_sequential_posterior():
    """The end term against P_L from L sequential covariance updates (an independent recursion),
    with and without process noise; no penalty here (no constraints)."""
    for q in (0.0, 2.5):
        ctx, x, s0, psi0, cov0, points, _, center = setup("default", m=1, steps=20, process_noise=q)
        ctx = dataclasses.replace(ctx, constraints=type(ctx.constraints)())
        f, _ = mission.mission_objective(x, s0, psi0, cov0, points[:, :1], np.ones(1), center, ctx)
        s = motion.plan_rollout(x, s0, psi0, ctx.fleet)[3]
        p = cov0[0]
        for ell in range(x.shape[1]):
            lin = ctx.model.linearize(points[0, :1], s[:, ell])
            p = posterior_covariance(p, lin.jac[0], lin.noise)
            if ell + 1 < x.shape[1]:
                p = p + q * np.eye(2)
        assert f[0] == pytest.approx(np.log(det2(p)), rel=1e-12, abs=1e-12)


def test_path_and_localization_terms_by_hand():
    ctx, x, s0, psi0, cov0, points, _, center = setup("default", m=1, steps=8)
    ctx = dataclasses.replace(ctx, constraints=type(ctx.constraints)(), criterion="A")
    pts, w1 = points[:, :1], np.ones(1)
    f0 = mission.mission_objective(x, s0, psi0, cov0, pts, w1, center, ctx)[0][0]
    f = mission.mission_objective(x, s0, psi0, cov0, pts, w1, center, ctx, 2.0, (0.5, 30.0))[0][0]
    s = motion.plan_rollout(x, s0, psi0, ctx.fleet)[3]
    p, extra = cov0[0], 0.0
    for ell in range(x.shape[1]):
        lin = ctx.model.linearize(pts[0], s[:, ell])
        p = posterior_covariance(p, lin.jac[0], lin.noise)
        tr = trace(p)
        extra += 2.0 / x.shape[1] * np.log(tr) + 0.5 * np.log1p(tr / 30.0**2)
    assert f == pytest.approx(f0 + extra, rel=1e-12)


@pytest.mark.parametrize("process_noise", [0.0, 2.5])
def test_deadline_term_by_hand(process_noise):
    """mu max(0, log(sum_q w_q trace P_d(p_q) / rho^2))^2 at step d, from an independent covariance
    recursion; zero where the expected error is below rho."""
    ctx, x, s0, psi0, cov0, points, weights, center = setup("default", m=1, steps=10, process_noise=process_noise)
    ctx = dataclasses.replace(ctx, constraints=type(ctx.constraints)())
    f0 = mission.mission_objective(x, s0, psi0, cov0, points, weights, center, ctx)[0][0]
    s = motion.plan_rollout(x, s0, psi0, ctx.fleet)[3]
    d = 4
    tr = np.zeros(len(weights))
    for q in range(len(weights)):
        p = cov0[0]
        for ell in range(d + 1):
            lin = ctx.model.linearize(points[0, q], s[:, ell])
            p = posterior_covariance(p, lin.jac[0], lin.noise)
            if ell < d:
                p = p + process_noise * np.eye(2)
        tr[q] = trace(p)
    expected = float(weights @ tr)
    for radius, mu in ((0.5 * np.sqrt(expected), 7.0), (2.0 * np.sqrt(expected), 7.0)):
        f = mission.mission_objective(
            x, s0, psi0, cov0, points, weights, center, ctx, 0.0, None, (np.array([d]), radius, mu)
        )[0][0]
        if radius < np.sqrt(expected):
            assert f - f0 == pytest.approx(mu * np.log(expected / radius**2) ** 2, rel=1e-9)
        else:
            assert f == pytest.approx(f0, rel=1e-12)


def test_greedy_localization_step_is_where_gradients_flight_gets_below_the_radius():
    """The predicted step against the same flight made by simulate's planner and steering (gradient,
    no noise on the path: the headings depend on the estimate, here held at the truth by a prior
    there), and the expected trace over hypotheses recomputed along that path independently."""
    pb = problem("default")
    w = pb.world
    ctx = plan_context(pb, "D", w.headings0[None])
    assert w.truth is not None
    state = PlanState(1, w.truth[None], pb.estimation.prior_cov[None], w.positions0[None], w.headings0[None])
    pts, wts = mission.hypotheses(state.estimate, state.cov_prior * 0.05)
    radius = 80.0
    k = int(mission.greedy_localization_step(state, ctx, radius, pts, wts)[0])
    # by hand: gradient's headings and steering, step after step
    from foxhunt.planning.planners import gradient

    s, psi, cov = state.positions, state.headings, state.cov_prior
    info = np.broadcast_to(np.linalg.inv(cov)[:, None], (1, 5, 2, 2))
    for step in range(1, ctx.steps + 1):
        hd = gradient(PlanState(step, state.estimate, cov, s, psi), ctx)
        psi, _ = motion.steer(hd, psi, s, state.estimate, ctx.fleet, ctx.constraints)
        s = motion.advance(s, psi, ctx.fleet.step_length)
        lin = ctx.model.linearize(state.estimate, s)
        cov = posterior_covariance(cov, lin.jac, lin.noise)
        for q in range(5):
            lq = ctx.model.linearize(pts[:, q], s)
            info = info.copy()
            info[:, q] += np.swapaxes(lq.jac, -1, -2) @ np.linalg.solve(lq.noise, lq.jac)
        if float(np.sum(trace(np.linalg.inv(info)) * wts)) <= radius**2:
            break
    assert k == step and 1 < k < ctx.steps
    # larger radius: no later; a radius no flight reaches: the mission's end
    assert mission.greedy_localization_step(state, ctx, 4 * radius, pts, wts)[0] <= k
    assert mission.greedy_localization_step(state, ctx, 1e-3, pts, wts)[0] == ctx.steps


def test_localization_deadline_given_off_and_frozen_once_passed():
    pb = problem("default", localize_deadline=42.0)
    w = pb.world
    ctx = plan_context(pb, "D", np.broadcast_to(w.headings0, (3, 2)))
    est = np.broadcast_to(pb.estimation.prior_mean, (3, 2)).copy()
    state = PlanState(
        1,
        est,
        np.broadcast_to(pb.estimation.prior_cov, (3, 2, 2)),
        np.broadcast_to(w.positions0, (3, 2, 2)),
        ctx.initial_headings,
    )
    deadline = mission.localization_deadline("mission", state, ctx)
    assert deadline is not None
    steps, radius, mu = deadline
    assert steps.tolist() == [42, 42, 42] and radius == 50.0 and mu == 10.0
    off = plan_context(problem("default", localize_penalty=0.0), "D", ctx.initial_headings)
    assert mission.localization_deadline("mission", state, off) is None
    auto = plan_context(problem_from_scenario(load_scenario("default")), "D", ctx.initial_headings)
    deadline = mission.localization_deadline("mission", state, auto)
    assert deadline is not None
    first = deadline[0].copy()
    assert np.all((1 < first) & (first < auto.steps))
    # a run whose deadline has passed keeps it, whatever the others' estimates do; the others' next
    # rollout, in slices of ROLLOUT_SLICE steps, ends where a whole one from the mission's start with
    # the posterior of its first slice does
    mem = auto.memory[mission.DEADLINE + "mission"]
    mem["steps"] = np.array([1, first[1], first[2]])
    later = dataclasses.replace(state, k=2, estimate=est + 2000.0)
    whole = mission.greedy_localization_step(dataclasses.replace(state, estimate=later.estimate), auto, 50.0)
    assert whole[1] - 1 > mission.ROLLOUT_SLICE  # this one takes more than a slice
    for k in range(2, 2 + -(-int(whole[1]) // mission.ROLLOUT_SLICE) + 1):
        deadline = mission.localization_deadline("mission", dataclasses.replace(later, k=k), auto)
        assert deadline is not None
        again = deadline[0]
    assert again[0] == 1 and again[1] == again[2] == whole[1] and again[1] != first[1]
    # the next rollout of a run starts ROLLOUT_EVERY steps after its last one began (k = 2), not before
    began = 2
    moved = dataclasses.replace(later, estimate=later.estimate - 1500.0)
    nxt = mission.greedy_localization_step(dataclasses.replace(state, estimate=moved.estimate), auto, 50.0)
    assert nxt[1] != whole[1]
    done = began + mission.ROLLOUT_EVERY + -(-int(nxt[1]) // mission.ROLLOUT_SLICE) - 1  # its last slice
    for step in range(k + 1, done + 1):
        deadline = mission.localization_deadline("mission", dataclasses.replace(moved, k=step), auto)
        assert deadline is not None
        assert deadline[0][1] == (whole[1] if step < done else nxt[1])


@pytest.mark.slow
def test_mission_localizes_about_as_early_as_gradient_and_without_the_deadline_it_does_not():
    """The deadline's point (the target: RMSE below 50 m within 1.1x gradient's time), on the
    bound (the RMSE's first crossing is too noisy at 4 runs): seeded, default scenario, criterion D;
    4 runs gave gradient 54 s, mission 56 s, and 71 s with localize_penalty = 0."""
    runs = range(4)

    def crossing(pb, planner):
        tr = simulate(pb, planner, "D", runs).kept_trajectories()
        b = np.sqrt(np.mean(tr.bound**2, axis=0))
        return int(np.flatnonzero(b < 50.0)[0]), float(b[-1])

    t_grad, _ = crossing(problem("default"), "gradient")
    t_mis, b_mis = crossing(problem("default"), "mission")
    t_off, b_off = crossing(problem("default", localize_penalty=0.0), "mission")
    assert t_mis <= 1.1 * t_grad < t_off
    assert b_mis <= 1.15 * b_off  # the end pays a little for it


def test_hypotheses_reproduce_the_posterior_mean_and_covariance():
    rng = np.random.default_rng(3)
    a = rng.normal(size=(5, 2, 2))
    cov = a @ np.swapaxes(a, -1, -2) * 1e4 + np.eye(2)
    mean = rng.normal(size=(5, 2)) * 1e3
    pts, w = mission.hypotheses(mean, cov)
    assert w.sum() == pytest.approx(1.0) and np.all(w > 0)
    mu = np.einsum("q,mqi->mi", w, pts)
    d = pts - mu[:, None]
    np.testing.assert_allclose(mu, mean, rtol=1e-12, atol=1e-9)
    np.testing.assert_allclose(np.einsum("q,mqi,mqj->mij", w, d, d), cov, rtol=1e-10)


def test_projected_lbfgs_finds_the_box_optimum_of_a_quadratic():
    """F = 1/2 (x - c)^T A (x - c) over [-1, 1]^n, a coupled A: the optimum from scipy's L-BFGS-B
    (an independent implementation); every run of the batch on its own."""
    rng = np.random.default_rng(0)
    m, n = 3, 12
    b = rng.normal(size=(m, n, n))
    a = b @ np.swapaxes(b, -1, -2) + n * np.eye(n)
    c = rng.normal(0.0, 2.0, (m, n))

    def fun(x):
        d = x[..., 0] - c
        ad = np.einsum("mij,mj->mi", a, d)
        return 0.5 * np.sum(d * ad, axis=1), ad[..., None]

    x, f = mission.projected_lbfgs(fun, np.zeros((m, n, 1)), 200)
    for i in range(m):
        ref = minimize(
            lambda v, a=a[i], c=c[i]: (0.5 * (v - c) @ a @ (v - c), a @ (v - c)),
            np.zeros(n),
            jac=True,
            method="L-BFGS-B",
            bounds=[(-1, 1)] * n,
            options={"ftol": 1e-15, "gtol": 1e-12},
        )
        np.testing.assert_allclose(x[i, :, 0], ref.x, atol=1e-6)
        assert f[i] <= ref.fun + 1e-9
    # run 1 alone follows the same path as in the batch
    alone, _ = mission.projected_lbfgs(
        lambda v: tuple(r[1:2] for r in fun(np.concatenate([x[:1], v, x[2:]]))), np.zeros((1, n, 1)), 200
    )
    assert np.array_equal(alone[0], x[1])


def test_projected_lbfgs_stops_converged_runs_and_evaluates_only_the_others():
    """With ftol a run stops at its first accepted step that lowers F by less than ftol; with
    subset the stopped runs are not evaluated again, and every run ends exactly where it ends
    alone or with every run evaluated every iteration."""
    rng = np.random.default_rng(1)
    m, n = 4, 10
    b = rng.normal(size=(m, n, n))
    a = b @ np.swapaxes(b, -1, -2) + np.linspace(0.5, 20.0, m)[:, None, None] * np.eye(n)
    c = rng.normal(0.0, 0.5, (m, n))
    seen = []

    def on(rows):
        def fun(x):
            seen.append(len(rows))
            d = x[..., 0] - c[rows]
            ad = np.einsum("mij,mj->mi", a[rows], d)
            return 0.5 * np.sum(d * ad, axis=1), ad[..., None]

        return fun

    everyone = np.arange(m)
    x0 = np.zeros((m, n, 1))
    x, f = mission.projected_lbfgs(on(everyone), x0, 100, ftol=1e-3, subset=on)
    assert min(seen) < m and len(seen) < 101  # runs stopped, the rest went on alone, all before 100
    full, f_full = mission.projected_lbfgs(on(everyone), x0, 100, ftol=1e-3)
    assert np.array_equal(x, full) and np.array_equal(f, f_full)
    for i in range(m):
        alone, _ = mission.projected_lbfgs(on(np.array([i])), x0[:1], 100, ftol=1e-3, subset=lambda r, i=i: on(r + i))
        assert np.array_equal(alone[0], x[i])
        best = minimize(lambda v, i=i: on(np.array([i]))(v[None, :, None])[0][0], np.zeros(n), bounds=[(-1, 1)] * n)
        assert best.fun - 1e-9 <= f[i] <= best.fun + 0.05  # near the optimum, not at it
    converged, _ = mission.projected_lbfgs(on(everyone), x0, 100)
    assert not np.array_equal(x, converged)  # ftol did stop early


def test_projected_lbfgs_patience_stops_after_that_many_small_steps_in_a_row():
    """patience p: a run stops after p accepted steps in a row each lowering F by less than ftol; with
    an ftol every step is below, after exactly p iterations (all accepted on this quadratic); with a
    useful ftol later than p = 1, and never higher."""
    rng = np.random.default_rng(2)
    m, n = 3, 6
    b = rng.normal(size=(m, n, n))
    a = b @ np.swapaxes(b, -1, -2) + 2.0 * np.eye(n)
    c = rng.normal(0.0, 0.3, (m, n))
    calls = []

    def fun(x):
        calls.append(1)
        d = x[..., 0] - c
        ad = np.einsum("mij,mj->mi", a, d)
        return 0.5 * np.sum(d * ad, axis=1), ad[..., None]

    x0 = np.zeros((m, n, 1))
    for p in (1, 2, 3):
        calls.clear()
        mission.projected_lbfgs(fun, x0, 50, ftol=1e9, patience=p)
        assert len(calls) == 1 + p
    calls.clear()
    _, f1 = mission.projected_lbfgs(fun, x0, 50, ftol=1e-3)
    one = len(calls)
    calls.clear()
    _, f3 = mission.projected_lbfgs(fun, x0, 50, ftol=1e-3, patience=3)
    assert len(calls) > one and np.all(f3 <= f1)


def test_blocked_gradient_is_the_block_sum():
    ctx, _, s0, psi0, cov0, points, weights, center = setup("tight", steps=20)

    def fun(v):
        return mission.mission_objective(v, s0, psi0, cov0, points, weights, center, ctx, 1.0)

    fz = mission.blocked(fun, 6, 20)
    z = np.random.default_rng(2).uniform(-1, 1, (2, 4, 2))
    _, g = fz(z)
    num = numerical_gradient(lambda v: fz(v)[0], z)
    assert np.max(np.abs(g - num)) <= 1e-5 * np.max(np.abs(num))


def test_target_step_follows_the_deadline():
    pb = problem("default", deadline=100.0)
    ctx = plan_context(pb, "D", pb.world.headings0[None])
    assert [mission.target_step(k, ctx) for k in (1, 100, 101, 300, 302)] == [100, 100, 300, 300, 302]
    assert mission.target_step(5, plan_context(problem("default"), "D", pb.world.headings0[None])) == 300


def test_planner_keys_are_validated_by_name():
    data = load_scenario("default").to_dict()
    for key, bad in (
        ("deadline", -1.0),
        ("path_weight", -0.5),
        ("localize_weight", "x"),
        ("localize_radius", 0.0),
        ("localize_deadline", 0.0),
        ("localize_penalty", -1.0),
    ):
        d = json.loads(json.dumps(data))
        d["planner"][key] = bad
        with pytest.raises(ScenarioError, match=f"planner.{key}"):
            validate_scenario(d)


def test_clairvoyant_needs_the_truth():
    pb = problem("default")
    ctx = plan_context(pb, "D", pb.world.headings0[None])  # not told the truth
    st = PlanState(
        1,
        pb.estimation.prior_mean[None],
        pb.estimation.prior_cov[None],
        pb.world.positions0[None],
        pb.world.headings0[None],
    )
    with pytest.raises(ValueError, match="true emitter position"):
        mission.clairvoyant(st, ctx)
    with pytest.raises(ValueError, match="only in simulation"):
        PlanEngine(pb, "clairvoyant", "D")


def test_plan_command_refuses_clairvoyant_in_one_line(capsys):
    assert cli.main(["plan", "default", "--planner", "clairvoyant"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "clairvoyant" in err and "simulation" in err


@pytest.fixture(scope="module")
def short_runs():
    """Planners on the first 90 s of the default scenario, criterion A, runs 0..2 (common noise)."""
    pb = problem("default", duration=90.0)
    out = {p: simulate(pb, p, "A", [0, 1, 2]) for p in ("gradient", "search", "toward", "mission", "clairvoyant")}
    return pb, out


def test_clairvoyant_is_the_limit_and_mission_approaches_it(short_runs):
    pb, out = short_runs
    bound = {p: r.sums.table(pb.dt)["bound"][-1] for p, r in out.items()}
    for p in ("gradient", "search", "toward", "mission"):
        assert bound["clairvoyant"] <= bound[p], bound
    assert bound["mission"] <= 1.5 * bound["clairvoyant"], bound
    assert bound["mission"] < 0.8 * bound["gradient"], bound
    rows = add_efficiency([study_row(r, pb) for r in out.values()])
    eff = {r["planner"]: r["efficiency"] for r in rows}
    assert eff["clairvoyant"] == 1.0 and all(0 < eff[p] < 1 for p in ("gradient", "search", "toward"))


def test_mission_and_clairvoyant_steps_are_feasible(short_runs):
    pb, out = short_runs
    for p in ("mission", "clairvoyant"):
        tr = out[p].kept_trajectories()
        assert not tr.infeasible.any()
        turn = np.abs(np.angle(np.exp(1j * np.diff(tr.headings, axis=1))))
        assert np.all(turn <= pb.world.fleet.max_turn + 1e-12)
        standoff = np.linalg.norm(tr.positions[:, 1:] - tr.est[:, :-1, None], axis=-1)
        assert np.all(standoff >= pb.world.constraints.standoff - 1e-6)


def test_mission_run_is_the_same_alone_or_in_a_batch():
    pb = problem("tight", duration=25.0)
    mission._COLD_PLANS.clear()
    batch = simulate(pb, "mission", "D", [0, 1, 2]).kept_trajectories()
    mission._COLD_PLANS.clear()
    alone = simulate(pb, "mission", "D", [2]).kept_trajectories()
    for name in ("positions", "headings", "est", "cov", "bound"):
        assert np.array_equal(getattr(batch, name)[2], getattr(alone, name)[0]), name


def test_add_efficiency_needs_the_limit_of_the_same_criterion():
    rows = [
        {"planner": "clairvoyant", "criterion": "D", "final_bound": 0.5},
        {"planner": "gradient", "criterion": "D", "final_bound": 2.0},
        {"planner": "gradient", "criterion": "A", "final_bound": 2.0},
    ]
    add_efficiency(rows)
    assert [r["efficiency"] for r in rows] == [1.0, 0.25, None]


def test_inflated_constraints_tighten_the_moving_ones_by_the_clearance():
    cons = problem("tight").world.constraints
    tight = cons.inflated(10.0)
    assert (tight.standoff, tight.min_separation, tight.max_separation) == (2010.0, 310.0, 8990.0)
    assert tight.area is not None and cons.area is not None  # the "tight" scenario has an area
    assert np.array_equal(tight.no_fly_radii, cons.no_fly_radii) and np.array_equal(tight.area, cons.area)
    # the standoff margin of a loiter circle near the estimate drops by exactly the clearance
    only = motion.Constraints(standoff=cons.standoff)
    pos, psi, est = np.array([2500.0, 300.0]), np.array(0.4), np.zeros(2)
    m0 = motion.zone_margin(pos, psi, 900.0, est, only)
    m1 = motion.zone_margin(pos, psi, 900.0, est, only.inflated(10.0))
    assert m1 == pytest.approx(m0 - 10.0, abs=1e-9)
    pair = np.array([[1000.0, 0.0]])
    assert motion.pair_margin(np.zeros(2), pair, tight) == pytest.approx(
        motion.pair_margin(np.zeros(2), pair, cons) - 10.0
    )
    off = motion.Constraints().inflated(10.0)  # off stays off
    assert not off.has_zones and not off.has_pairs


@pytest.mark.slow
def test_mission_keeps_clear_of_the_standoff_boundary_on_tight():
    """tight: runs that rode the standoff circle or the 9 km link exactly were left with no
    feasible heading when the estimate moved (criterion A, runs 9-11: 4 steps; E, run 4, passing
    between the no-fly circle and the standoff: 61 steps) before mission kept room to them."""
    pb = problem("tight")
    for crit, runs in (("A", [9, 10, 11]), ("E", [4])):
        mission._COLD_PLANS.clear()
        tr = simulate(pb, "mission", crit, runs).kept_trajectories()
        assert not tr.infeasible.any(), crit


def test_the_engine_plans_before_the_first_observation(monkeypatch):
    """PlanEngine makes mission's cold plan when it starts; a first observation away from the
    scenario's start refines it (no multistart while answering)."""
    pb = problem("default", duration=30.0)
    mission._COLD_PLANS.clear()
    engine = PlanEngine(pb, "mission", "D")
    assert set(engine.prepared) == {"prepared:mission"} and engine.prepared["prepared:mission"].shape == (1, 30, 2)

    def no_multistart(*args, **kwargs):
        raise AssertionError("a cold multistart while answering")

    monkeypatch.setattr(mission, "multistart", no_multistart)
    w = pb.world
    obs = Observation(w.positions0 + [150.0, -80.0], w.headings0 + 0.05, w.fleet.altitude)
    cmd = engine.step(obs)
    assert engine.ctx is not None
    assert "prepared:mission" not in engine.ctx.memory and engine.ctx.memory["mission"]["k"] == 1
    assert not cmd.flags and np.all(np.isfinite(cmd.waypoints))
