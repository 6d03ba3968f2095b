"""Tests of the search and horizon planners (SPEC section 4)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from foxhunt import scenario, sim
from foxhunt.linalg import wrap_angle
from foxhunt.models import tdoa
from foxhunt.planning import criteria, motion, planners
from foxhunt.scenario_to_problem import problem_from_scenario


def problem(name="default", duration=None, **planner_keys):
    sc = scenario.load_scenario(name)
    if duration is not None:
        sc = sc.with_overrides(duration=duration)
    if planner_keys:
        sc = sc.with_overrides(planner=planner_keys)
    return problem_from_scenario(sc)


CONSTRAINED = motion.Constraints(
    standoff=1000.0,
    min_separation=300.0,
    max_separation=3000.0,
    no_fly_centers=np.array([[4000.0, 4000.0]]),
    no_fly_radii=np.array([800.0]),
    area=np.array([[0.0, 0.0], [8000.0, 8000.0]]),
)


def random_state(rng, m=5, n=2, cons=motion.Constraints(), criterion="D", q=0.0, options=None):
    """Random estimates, covariances, positions and headings, and a context with these constraints."""
    a = rng.normal(size=(m, 2, 2))
    cov = a @ np.swapaxes(a, -1, -2) * 1e5 + 1e4 * np.eye(2)
    est = rng.uniform(3000.0, 7000.0, (m, 2))
    s = rng.uniform(1500.0, 5500.0, (m, n, 2))
    psi = rng.uniform(-np.pi, np.pi, (m, n))
    fleet = motion.Fleet(
        np.array([40.0, 30.0, 50.0, 40.0])[:n], np.deg2rad([6.0, 4.0, 8.0, 5.0])[:n], rng.uniform(500.0, 1500.0, n), 1.0
    )
    ctx = planners.PlanContext(
        fleet,
        cons,
        criterion,
        tdoa.TdoaModel(fleet.altitude, 1e-8, 20.0),
        est,
        psi,
        options=options or planners.PlannerOptions(),
        process_cov=q * np.eye(2),
    )
    return planners.PlanState(1, est, cov, s, psi), ctx


def plan_value(state, ctx, headings):
    """J of the one-step predicted posterior at the waypoints reached with `headings` (M, N)."""
    s = motion.advance(state.positions, headings, ctx.fleet.step_length)
    return criteria.criterion_value(ctx.criterion, state.cov_prior, state.estimate, s, ctx.model)


def all_margins(state, ctx, headings):
    """Smallest margin over every UAV of the waypoints reached with `headings` (M, N), by motion's rules."""
    f, n = ctx.fleet, headings.shape[1]
    s = motion.advance(state.positions, headings, f.step_length)
    out = np.full(len(headings), np.inf)
    for i in range(n):
        others = s[:, [j for j in range(n) if j != i]]
        mi = motion.waypoint_margin(
            state.positions[:, i], headings[:, i : i + 1], i, others, state.estimate, f, ctx.constraints
        )[:, 0]
        out = np.minimum(out, mi)
    return out


# --------------------------------------------------------------------------- search


@pytest.mark.parametrize("criterion", ["D", "A", "E"])
@pytest.mark.parametrize("cons", [motion.Constraints(), CONSTRAINED], ids=["free", "constrained"])
def test_search_n2_is_the_brute_force_optimum_over_the_grid(criterion, cons):
    """An independent loop over every pair: same value as the batched (M, G, G) search."""
    rng = np.random.default_rng(3)
    g = 7
    st, ctx = random_state(rng, m=8, cons=cons, criterion=criterion, options=planners.PlannerOptions(grid=g))
    out, j = planners.search_headings(st, ctx)
    half = ctx.fleet.max_turn
    for m in range(8):
        best, best_j = None, np.inf
        for a in np.linspace(-1, 1, g):
            for b in np.linspace(-1, 1, g):
                hd = st.headings[m : m + 1] + np.array([[a * half[0], b * half[1]]])
                sub = planners.PlanState(
                    1, st.estimate[m : m + 1], st.cov_prior[m : m + 1], st.positions[m : m + 1], st.headings[m : m + 1]
                )
                if all_margins(sub, ctx, hd)[0] >= -motion.FEASIBILITY_TOL:
                    v = plan_value(sub, ctx, hd)[0]
                    if v < best_j:
                        best, best_j = hd[0], v
        if best is None:  # nothing feasible: steer decided, no value
            assert np.isnan(j[m])
            continue
        np.testing.assert_allclose(j[m], best_j, rtol=1e-12)
        np.testing.assert_allclose(wrap_angle(out[m] - best), 0.0, atol=1e-12)
    if cons is CONSTRAINED:
        assert np.isfinite(j).sum() >= 3  # the constrained case did test feasible optima


def test_search_d_maximizes_h_p_ht_the_rank_one_closed_form():
    """N = 2: det P+ = det P^- sigma^2 / (sigma^2 + H P^- H^T), so D-search maximizes H P^- H^T."""
    rng = np.random.default_rng(4)
    st, ctx = random_state(rng, m=20, options=planners.PlannerOptions(grid=11))
    _out, j = planners.search_headings(st, ctx)
    f = ctx.fleet
    grid = planners.arc_grid(st.headings, f, 11)
    sig2 = ctx.model.noise_cov()[0, 0]
    best = np.full(20, -np.inf)
    for a in range(11):
        for b in range(11):
            hd = np.stack([grid[:, 0, a], grid[:, 1, b]], axis=-1)
            s = motion.advance(st.positions, hd, f.step_length)
            h = tdoa.jacobian(st.estimate, s, f.altitude, ctx.model.emitter_altitude)[:, 0]
            best = np.maximum(best, np.einsum("mi,mij,mj->m", h, st.cov_prior, h))
    det = st.cov_prior[:, 0, 0] * st.cov_prior[:, 1, 1] - st.cov_prior[:, 0, 1] ** 2
    np.testing.assert_allclose(j, det * sig2 / (sig2 + best), rtol=1e-9)


def test_search_n3_is_a_coordinatewise_optimum():
    """After enough sweeps no single UAV can improve J by another feasible grid heading."""
    rng = np.random.default_rng(5)
    g = 9
    st, ctx = random_state(rng, m=10, n=3, criterion="A", options=planners.PlannerOptions(grid=g, sweeps=30))
    out, j = planners.search_headings(st, ctx)
    np.testing.assert_allclose(j, plan_value(st, ctx, out), rtol=1e-12)
    grid = planners.arc_grid(st.headings, ctx.fleet, g)
    for i in range(3):
        for a in range(g):
            hd = out.copy()
            hd[:, i] = grid[:, i, a]
            assert np.all(plan_value(st, ctx, hd) >= j * (1 - 1e-12))
    # and it beats flying straight on
    assert np.all(j <= plan_value(st, ctx, st.headings) * (1 + 1e-12))


@pytest.mark.slow
def test_search_default_grid_is_within_0p1_percent_of_the_arc_optimum():
    """On states along real gradient runs (default scenario, 3 criteria): the default grid's optimum
    against a 201-point grid. docs/planners.md has the full measurement (benchmarks/study_planners.py)."""
    pr = problem(duration=120.0)
    worst = 0.0
    for crit in "DAE":
        tr = sim.simulate(pr, "gradient", crit, [0, 1]).kept_trajectories()
        st = planners.PlanState(
            1,
            tr.est[:, :-1:4].reshape(-1, 2),
            tr.cov[:, :-1:4].reshape(-1, 2, 2),
            tr.positions[:, :-1:4].reshape(-1, 2, 2),
            tr.headings[:, :-1:4].reshape(-1, 2),
        )
        ctx = planners.PlanContext(
            pr.world.fleet,
            pr.world.constraints,
            crit,
            pr.world.model,
            st.estimate,
            st.headings,
            options=pr.planner_options,
        )
        _, j = planners.search_headings(st, ctx)
        _, j_fine = planners.search_headings(st, ctx, points=201)
        assert np.all(np.isfinite(j)) and np.all(j >= j_fine * (1 - 1e-12))
        worst = max(worst, float(np.max(j / j_fine - 1)))
    assert worst < 1e-3


def test_search_and_horizon_headings_are_kept_by_steering(monkeypatch):
    """In the closed loop the simulation's steering leaves their headings as they are (feasible)."""
    seen = []
    real = motion.steer_and_advance  # what the simulation calls, and motion.steer too

    def spy(desired, heading, s, estimate, fleet, cons):
        out, pos, bad = real(desired, heading, s, estimate, fleet, cons)
        seen.append((desired, out, bad))
        return out, pos, bad

    monkeypatch.setattr(motion, "steer_and_advance", spy)
    for name, planner in (("tight", "search"), ("tight", "horizon"), ("three_uav", "search")):
        seen.clear()
        sim.simulate(problem(name, duration=60.0), planner, "D", [0, 1])
        # the simulation's calls are every other one for horizon (it calls steer itself first)
        calls = seen[1::2] if planner == "horizon" else seen
        assert len(calls) == 60
        for desired, out, bad in calls:
            np.testing.assert_allclose(wrap_angle(out - desired)[~bad], 0.0, atol=1e-12)


def test_search_and_horizon_are_listed_and_use_the_criterion(monkeypatch, capsys):
    for name in ("search", "horizon"):
        assert planners.get_planner(name).uses_criterion
    from foxhunt.apps import cli

    # the CLI's choices come from the registry: a name it holds parses, one it does not is a
    # usage error, until it is registered
    argv = ["montecarlo", "default", "--runs", "2", "--planner", "search", "horizon", "test_only_planner"]
    with pytest.raises(SystemExit) as exc:
        cli.build_parser().parse_args(argv)
    assert exc.value.code == 2 and "test_only_planner" in capsys.readouterr().err
    monkeypatch.setitem(planners.PLANNERS, "test_only_planner", planners.get_planner("straight"))
    assert cli.build_parser().parse_args(argv).planner == ["search", "horizon", "test_only_planner"]


# --------------------------------------------------------------------------- horizon


def fd_objective(x, st, ctx, eps=1e-4):
    g = np.zeros_like(x)
    for ell, i in np.ndindex(*x.shape[1:]):
        xp, xm = x.copy(), x.copy()
        xp[:, ell, i] += eps
        xm[:, ell, i] -= eps
        g[:, ell, i] = (planners.horizon_objective(xp, st, ctx)[0] - planners.horizon_objective(xm, st, ctx)[0]) / (
            2 * eps
        )
    return g


@pytest.mark.parametrize("criterion", ["D", "A", "E"])
@pytest.mark.parametrize("n,cons", [(2, motion.Constraints()), (3, CONSTRAINED)], ids=["n2-free", "n3-constrained"])
def test_horizon_gradient_matches_central_finite_differences(criterion, n, cons):
    """Through H = 6 covariance updates with process noise, the motion, and the penalties
    (the constrained case has active standoff, no-fly, area and separation terms)."""
    rng = np.random.default_rng(6)
    st, ctx = random_state(rng, m=5, n=n, cons=cons, criterion=criterion, q=3.0)
    x = rng.uniform(-0.9, 0.9, (5, 6, n))
    _f, g = planners.horizon_objective(x, st, ctx)
    if cons is CONSTRAINED:
        assert np.all(planners._plan_penalty(*_plan_path(x, st, ctx), st.estimate, ctx)[0] > 0)
    gf = fd_objective(x, st, ctx)
    # FD error ~ eps^2 f''' + roundoff |f| 1e-16 / eps ~ 1e-8 relative to |g| ~ 1e2
    np.testing.assert_allclose(g, gf, rtol=1e-5, atol=1e-6 * np.abs(g).max())


def _plan_path(x, st, ctx) -> tuple[np.ndarray, np.ndarray]:
    half = np.minimum(ctx.fleet.max_turn, np.pi)
    psi = st.headings[:, None, :] + np.cumsum(x * half, axis=1)
    s = st.positions[:, None] + np.cumsum(
        ctx.fleet.step_length[:, None] * np.stack([np.cos(psi), np.sin(psi)], axis=-1), axis=1
    )
    return s, psi


def test_horizon_objective_h1_is_log_of_the_one_step_criterion():
    rng = np.random.default_rng(7)
    st, ctx = random_state(rng, m=6, criterion="E")
    x = rng.uniform(-1, 1, (6, 1, 2))
    f, _ = planners.horizon_objective(x, st, ctx)
    hd = st.headings + x[:, 0] * ctx.fleet.max_turn
    np.testing.assert_allclose(f, np.log(plan_value(st, ctx, hd)), rtol=1e-12)


def test_horizon_objective_without_process_noise_is_the_information_sum():
    """Q = 0: P_H^+ = (P^-^-1 + sum_l H_l^T R^-1 H_l)^-1, an independent closed form."""
    rng = np.random.default_rng(8)
    st, ctx = random_state(rng, m=4, n=3, criterion="A")
    x = rng.uniform(-1, 1, (4, 5, 3))
    s, _ = _plan_path(x, st, ctx)
    f = ctx.fleet
    info = np.linalg.inv(st.cov_prior)
    for ell in range(5):
        h = tdoa.jacobian(st.estimate, s[:, ell], f.altitude, ctx.model.emitter_altitude)
        info = info + np.swapaxes(h, -1, -2) @ np.linalg.inv(ctx.model.noise_cov()) @ h
    want = np.log(np.trace(np.linalg.inv(info), axis1=-2, axis2=-1))
    np.testing.assert_allclose(planners.horizon_objective(x, st, ctx)[0], want, rtol=1e-10)


def test_zone_margin_gradient_is_motions_margin_and_its_derivative():
    rng = np.random.default_rng(9)
    st, ctx = random_state(rng, m=7, n=3, cons=CONSTRAINED)
    f = ctx.fleet
    est = st.estimate[:, None, :]
    m, ds, dpsi = planners.zone_margin_gradient(st.positions, st.headings, est, f, CONSTRAINED)
    want = np.stack(
        [
            motion.zone_margin(
                st.positions[:, i],
                st.headings[:, i],
                f.loiter_radius[i],
                st.estimate,
                CONSTRAINED,
                f.loiter_half_turn[i],
            )
            for i in range(3)
        ],
        axis=1,
    )
    np.testing.assert_array_equal(m, want)
    np.testing.assert_array_equal(planners.zone_margins(st.positions, st.headings, est, f, CONSTRAINED), want)
    eps = 1e-5
    for a in range(2):
        d = np.zeros(2)
        d[a] = eps
        fd = (
            planners.zone_margin_gradient(st.positions + d, st.headings, est, f, CONSTRAINED)[0]
            - planners.zone_margin_gradient(st.positions - d, st.headings, est, f, CONSTRAINED)[0]
        ) / (2 * eps)
        np.testing.assert_allclose(ds[..., a], fd, atol=1e-6)
    fd = (
        planners.zone_margin_gradient(st.positions, st.headings + 1e-7, est, f, CONSTRAINED)[0]
        - planners.zone_margin_gradient(st.positions, st.headings - 1e-7, est, f, CONSTRAINED)[0]
    ) / 2e-7
    np.testing.assert_allclose(dpsi, fd, rtol=1e-5, atol=1e-4)


def test_plan_penalty_gradient_where_some_waypoints_violate():
    """_plan_penalty takes the zones' gradient only at the waypoints with a violated zone: its
    gradient against central differences on plans part inside, part outside the zones."""
    rng = np.random.default_rng(12)
    st, ctx = random_state(rng, m=3, n=3, cons=CONSTRAINED)
    s = rng.uniform(-500.0, 8500.0, (3, 6, 3, 2))
    psi = rng.uniform(-np.pi, np.pi, (3, 6, 3))
    zm = planners.zone_margins(s, psi, st.estimate[:, None, None, :], ctx.fleet, CONSTRAINED)
    assert 0 < np.mean(zm < 0) < 0.9  # both kinds
    _, ds, dpsi = planners._plan_penalty(s, psi, st.estimate, ctx)
    eps = 1e-4
    for idx in np.ndindex(s.shape):
        sp, sm = s.copy(), s.copy()
        sp[idx] += eps
        sm[idx] -= eps
        fd = planners._plan_penalty(sp, psi, st.estimate, ctx)[0] - planners._plan_penalty(sm, psi, st.estimate, ctx)[0]
        np.testing.assert_allclose(ds[idx], fd[idx[0]] / (2 * eps), rtol=1e-4, atol=1e-7)
    for idx in np.ndindex(psi.shape):
        pp, pm = psi.copy(), psi.copy()
        pp[idx] += 1e-7
        pm[idx] -= 1e-7
        fd = planners._plan_penalty(s, pp, st.estimate, ctx)[0] - planners._plan_penalty(s, pm, st.estimate, ctx)[0]
        np.testing.assert_allclose(dpsi[idx], fd[idx[0]] / 2e-7, rtol=1e-4, atol=1e-5)


def test_horizon_h1_reaches_the_search_optimum():
    """With H = 1 the plan is the one-step optimum over the arc: at most the 201-point grid's
    value plus 1e-6 relative (the arc optimum of a smooth J lies between grid points)."""
    rng = np.random.default_rng(10)
    for crit in "DAE":
        st, ctx = random_state(rng, m=12, criterion=crit)
        _x, f = planners.horizon_plan(st, ctx, np.zeros((12, 1, 2)), 60)
        _, j_grid = planners.search_headings(st, ctx, points=201)
        assert np.all(np.exp(f) <= j_grid * (1 + 1e-6)), (crit, np.exp(f) / j_grid - 1)


def test_horizon_plan_descends_monotonically_and_stays_in_the_box():
    rng = np.random.default_rng(11)
    st, ctx = random_state(rng, m=6, n=3, cons=CONSTRAINED, q=1.0)
    x0 = rng.uniform(-1, 1, (6, 4, 3))
    f_prev = planners.horizon_objective(x0, st, ctx)[0]
    x = x0
    for _ in range(5):
        x, f = planners.horizon_plan(st, ctx, x, 3)
        assert np.all(f <= f_prev) and np.all(np.abs(x) <= 1.0)
        f_prev = f
    assert np.all(f < planners.horizon_objective(x0, st, ctx)[0])


@pytest.mark.parametrize(
    "name,planner", [("tight", "horizon"), ("three_uav", "horizon"), ("tight", "search"), ("three_uav", "search")]
)
def test_run_alone_equals_run_in_a_batch(name, planner):
    """Nothing is shared across runs (horizon's plan is kept per run): run 1 alone is bit-identical
    to run 1 among others."""
    pr = problem(name, duration=25.0, horizon=4, iterations=3)
    a = sim.simulate(pr, planner, "A", [1]).kept_trajectories()
    b = sim.simulate(pr, planner, "A", [0, 1, 2]).kept_trajectories()
    for f in dataclasses.fields(a):
        np.testing.assert_array_equal(getattr(a, f.name)[0], getattr(b, f.name)[1])


def test_horizon_warm_starts_from_the_shifted_plan(monkeypatch):
    """Each step after the first starts from the previous plan shifted by one step (last step straight)."""
    starts = []
    real = planners.horizon_plan

    def spy(state, ctx, x0, iterations):
        starts.append((x0.copy(), iterations))
        x, f = real(state, ctx, x0, iterations)
        starts.append((x.copy(), None))
        return x, f

    monkeypatch.setattr(planners, "horizon_plan", spy)
    sim.simulate(problem(duration=5.0, horizon=3, iterations=2), "horizon", "D", [0, 4])
    assert [it for _, it in starts[0::2]] == [8, 2, 2, 2, 2]
    np.testing.assert_array_equal(starts[0][0], 0.0)
    for k in range(1, 5):
        prev, (x0, _) = starts[2 * k - 1][0], starts[2 * k]
        np.testing.assert_array_equal(x0[:, :-1], prev[:, 1:])
        np.testing.assert_array_equal(x0[:, -1], 0.0)


def test_horizon_plan_beats_the_greedy_rollout_on_its_objective():
    """Over 8 steps, on 30 seeded random states per criterion: horizon's plan (100 iterations from
    straight ahead) is at least as good as flying search's choice step after step on 90 % of the
    states, and lowers J after the 8 steps by more than 5 % on at least a fifth of them (measured:
    up to a factor 2.3). The descent is local: on 1 of these 90 states it ends 6 % worse in J."""
    rng = np.random.default_rng(12)
    for crit in "DAE":
        st, ctx = random_state(rng, m=30, criterion=crit, options=planners.PlannerOptions(grid=41))
        xg = planners.greedy_plan(st, ctx, 8)
        fg, _ = planners.horizon_objective(xg, st, ctx)
        _, fh = planners.horizon_plan(st, ctx, np.zeros_like(xg), 100)
        assert np.mean(fh <= fg + 1e-9) >= 0.9, crit
        assert np.mean(fh < fg + np.log(0.95)) >= 0.2, crit
