"""Tests of foxhunt.planners (SPEC section 4): the gradient planner, the baselines, the registry."""

from __future__ import annotations

import numpy as np
import pytest

from foxhunt import scenario, sim
from foxhunt.linalg import wrap_angle
from foxhunt.models import tdoa
from foxhunt.planning import criteria, motion, planners
from foxhunt.scenario_to_problem import problem_from_scenario

BASE = scenario.load_scenario("default").model_dump()


def problem(duration=None, constraints=None, uav=None, **top):
    """The default scenario with some keys replaced; constraints={} switches all of them off."""
    d = {**BASE, **top}
    if duration is not None:
        d["duration"] = duration
    if constraints is not None:
        d["constraints"] = constraints
    if uav is not None:
        d["uav"] = [{**BASE["uav"][i], **u} for i, u in enumerate(uav)]
    return problem_from_scenario(scenario.validate_scenario(d))


def random_state(rng, m=6, n=3):
    """A PlanState/PlanContext pair with random positions, estimates and covariances."""
    a = rng.normal(size=(m, 2, 2))
    cov = a @ np.swapaxes(a, -1, -2) * 1e6 + 1e5 * np.eye(2)
    est = rng.uniform(3000.0, 7000.0, (m, 2))
    s = rng.uniform(-2000.0, 2000.0, (m, n, 2))
    psi = rng.uniform(-np.pi, np.pi, (m, n))
    f = motion.Fleet(np.full(n, 40.0), np.deg2rad(np.full(n, 6.0)), rng.uniform(500.0, 1500.0, n), 1.0)
    ctx = planners.PlanContext(
        fleet=f,
        constraints=motion.Constraints(),
        criterion="D",
        model=tdoa.TdoaModel(f.altitude, 1e-8, 25.0),
        prior_mean=est.copy(),
        initial_headings=psi.copy(),
    )
    return planners.PlanState(1, est, cov, s, psi), ctx


def fd_gradient(name, st, ctx, h=0.03):
    """Central finite differences of criteria.criterion_value with respect to every UAV position."""
    g = np.zeros_like(st.positions)
    for i in range(st.positions.shape[1]):
        for a in range(2):
            sp, sm = st.positions.copy(), st.positions.copy()
            sp[:, i, a] += h
            sm[:, i, a] -= h
            args = (ctx.model,)
            jp = criteria.criterion_value(name, st.cov_prior, st.estimate, sp, *args)
            jm = criteria.criterion_value(name, st.cov_prior, st.estimate, sm, *args)
            g[:, i, a] = (jp - jm) / (2 * h)
    return g


# --------------------------------------------------------------------------- gradient


@pytest.mark.parametrize("name", ["D", "A", "E"])
def test_gradient_planner_heads_along_negative_gradient(name):
    rng = np.random.default_rng(10)
    st, ctx = random_state(rng)
    ctx = planners.PlanContext(**{**ctx.__dict__, "criterion": name})
    out = planners.get_planner("gradient").fn(st, ctx)
    _, g = criteria.criterion_gradient(name, st.cov_prior, st.estimate, st.positions, ctx.model)
    assert out.shape == st.headings.shape
    np.testing.assert_allclose(wrap_angle(out - np.arctan2(-g[..., 1], -g[..., 0])), 0.0, atol=1e-12)
    # and that is downhill for the criterion itself (finite differences, independent of the
    # analytic gradient): the direction agrees with -grad J to 1e-5 rad (FD error ~1e-6 here)
    gf = fd_gradient(name, st, ctx)
    np.testing.assert_allclose(wrap_angle(out - np.arctan2(-gf[..., 1], -gf[..., 0])), 0.0, atol=1e-5)


def test_gradient_planner_keeps_heading_where_gradient_vanishes(monkeypatch):
    rng = np.random.default_rng(11)
    st, ctx = random_state(rng)
    real = criteria.criterion_gradient

    def fake(*args):
        value, g = real(*args)
        g = g.copy()
        g[0, 1] = 0.0  # run 0, UAV 2: flat
        g[3, 0] = 0.0
        return value, g

    monkeypatch.setattr(criteria, "criterion_gradient", fake)
    out = planners.gradient(st, ctx)
    assert out[0, 1] == st.headings[0, 1] and out[3, 0] == st.headings[3, 0]
    _, g = real("D", st.cov_prior, st.estimate, st.positions, ctx.model)
    want = np.arctan2(-g[..., 1], -g[..., 0])
    mask = np.ones(out.shape, dtype=bool)
    mask[0, 1] = mask[3, 0] = False
    np.testing.assert_allclose(wrap_angle(out - want)[mask], 0.0, atol=1e-12)


def step1_direction(pr, name="D"):
    """-grad J direction at the start (prior mean, prior covariance + Q, initial positions)."""
    cov = pr.estimation.prior_cov + pr.estimation.transition.covar(pr.dt)
    _, g = criteria.criterion_gradient(
        name, cov[None], pr.estimation.prior_mean[None], pr.world.positions0[None], pr.world.model
    )
    return np.arctan2(-g[0, :, 1], -g[0, :, 0])


def test_gradient_closed_loop_step1_with_large_turn_rate_is_the_gradient_direction():
    pr = problem(duration=3.0, constraints={}, uav=[{"max_turn_rate": 360.0}, {"max_turn_rate": 360.0}])
    tr = sim.simulate(pr, "gradient", "D", [0, 1]).kept_trajectories()
    want = step1_direction(pr)
    # far from the initial headings, so the test would notice a missing turn
    assert np.all(np.abs(wrap_angle(want - pr.world.headings0)) > np.deg2rad(10.0))
    np.testing.assert_allclose(wrap_angle(tr.headings[:, 1] - want), 0.0, atol=1e-12)
    step = 40.0 * np.stack([np.cos(want), np.sin(want)], axis=-1)
    np.testing.assert_allclose(tr.positions[:, 1] - pr.world.positions0, np.broadcast_to(step, (2, 2, 2)), atol=1e-9)


def test_gradient_closed_loop_step1_with_small_turn_rate_is_the_nearest_arc_edge():
    pr = problem(duration=3.0, constraints={}, uav=[{"max_turn_rate": 2.0}, {"max_turn_rate": 2.0}])
    tr = sim.simulate(pr, "gradient", "D", [0]).kept_trajectories()
    want = step1_direction(pr)
    delta = wrap_angle(want - pr.world.headings0)
    max_turn = np.deg2rad(2.0)
    assert np.all(np.abs(delta) > max_turn)  # the gradient direction is outside the arc
    edge = pr.world.headings0 + np.sign(delta) * max_turn
    np.testing.assert_allclose(wrap_angle(tr.headings[0, 1] - edge), 0.0, atol=1e-12)


# --------------------------------------------------------------------------- baselines


def test_straight_keeps_initial_headings():
    uav = [{"heading": 30.0, "speed": 40.0}, {"heading": -135.0, "speed": 25.0}]
    pr = problem(duration=50.0, constraints={}, uav=uav)
    tr = sim.simulate(pr, "straight", "D", [0, 3]).kept_trajectories()
    psi0 = np.deg2rad([30.0, -135.0])
    np.testing.assert_allclose(wrap_angle(tr.headings - psi0), 0.0, atol=1e-15)
    k = np.arange(pr.steps + 1)[:, None, None]
    step = np.array([40.0, 25.0])[:, None] * np.stack([np.cos(psi0), np.sin(psi0)], -1)
    want = pr.world.positions0 + k * step  # (K+1, N, 2)
    np.testing.assert_allclose(tr.positions, np.broadcast_to(want, tr.positions.shape), rtol=0, atol=1e-9)


def circle_guidance_radius(pr):
    return max(pr.world.constraints.standoff or 0.0, pr.world.fleet.turn_radius[0])


@pytest.mark.parametrize("standoff,tol", [(1000.0, 0.01), (200.0, 0.06)])
def test_orbit_converges_to_circle_around_prior_mean(standoff, tol):
    """Radius max(standoff, v / omega), counter-clockwise. The 40 m steps settle on a cycle
    just outside the circle: 0.76 % outside at the 1000 m standoff. With the standoff below
    the turn radius the field asks for slightly more than the maximum turn on the circle,
    so the UAVs settle further outside it (4.99 %); hence the wider tolerance there."""
    pr = problem(duration=400.0, constraints={**BASE["constraints"], "standoff": standoff})
    tr = sim.simulate(pr, "orbit", "D", [0, 1]).kept_trajectories()
    rho = circle_guidance_radius(pr)
    rel = tr.positions[:, -50:] - pr.estimation.prior_mean
    d = np.linalg.norm(rel, axis=-1)
    assert np.all((d >= rho) & (d <= (1.0 + tol) * rho)), (d.min() / rho, d.max() / rho)
    vel = np.diff(tr.positions[:, -51:], axis=1)
    cross = rel[..., 0] * vel[..., 1] - rel[..., 1] * vel[..., 0]
    assert np.all(cross > 0)  # counter-clockwise


def test_toward_ends_circling_the_estimate_at_the_standoff():
    pr = problem(duration=400.0, constraints={**BASE["constraints"], "standoff": 1500.0})
    tr = sim.simulate(pr, "toward", "D", [0, 1]).kept_trajectories()
    # it localized: within 5 bounds (seeds 0-5 gave 0.9-2.5; the bound is 0.82 m here)
    assert np.all(np.linalg.norm(tr.est[:, -1] - pr.world.truth, axis=-1) < 5.0 * tr.bound[:, -1])
    # on a cycle 0.32-0.36 % outside the standoff circle (seeds 0-5)
    d = np.linalg.norm(tr.positions[:, -50:] - tr.est[:, -50:, None, :], axis=-1)
    assert np.all((d >= 1500.0) & (d <= 1.01 * 1500.0)), (d.min(), d.max())
    # it did fly there: it started far away
    assert np.all(np.linalg.norm(pr.world.positions0 - pr.world.truth, axis=-1) > 6000.0)


# --------------------------------------------------------------------------- registry


def test_planners_registered_by_name():
    for name in ("gradient", "straight", "toward", "orbit"):
        p = planners.get_planner(name)
        assert p is planners.PLANNERS[name] and p.name == name and callable(p.fn)
    assert planners.get_planner("gradient").uses_criterion
    assert not any(planners.get_planner(n).uses_criterion for n in ("straight", "toward", "orbit"))
    with pytest.raises(ValueError, match="no_such_planner"):
        planners.get_planner("no_such_planner")
    pr = problem(duration=2.0)
    with pytest.raises(ValueError, match="no_such_planner"):
        sim.simulate(pr, "no_such_planner", "D", [0])


@pytest.fixture
def fixed_planner():
    """A planner registered for one test: heads 45 deg and records what it is shown."""
    calls = []

    @planners.register_planner("test_fixed_45")
    def fixed(state, ctx):
        calls.append((state, ctx))
        return np.full(state.headings.shape, np.deg2rad(45.0))

    yield calls
    planners.PLANNERS.pop("test_fixed_45", None)


def test_registered_planner_is_used_by_simulate(fixed_planner):
    calls = fixed_planner
    uav = [{"max_turn_rate": 360.0}, {"max_turn_rate": 360.0}]
    pr = problem(duration=20.0, constraints={}, uav=uav, estimator={"method": "ekf", "process_noise": 2.0})
    tr = sim.simulate(pr, "test_fixed_45", "D", [2, 5]).kept_trajectories()
    np.testing.assert_allclose(wrap_angle(tr.headings[:, 1:] - np.deg2rad(45.0)), 0.0, atol=1e-12)
    k = np.arange(pr.steps + 1)[:, None, None]
    want = pr.world.positions0 + k * 40.0 * np.sqrt(0.5) * np.ones(2)
    np.testing.assert_allclose(tr.positions, np.broadcast_to(want, tr.positions.shape), atol=1e-9)
    # what the planner was shown before step k: the state after step k-1, P^- = P_{k-1} + Q
    assert [st.k for st, _ in calls] == list(range(1, pr.steps + 1))
    for st, ctx in calls:
        k = st.k
        np.testing.assert_array_equal(st.estimate, tr.est[:, k - 1])
        np.testing.assert_allclose(st.cov_prior, tr.cov[:, k - 1] + 2.0 * np.eye(2), rtol=1e-14)
        np.testing.assert_array_equal(st.positions, tr.positions[:, k - 1])
        np.testing.assert_array_equal(st.headings, tr.headings[:, k - 1])
        np.testing.assert_array_equal(ctx.prior_mean, np.broadcast_to(pr.estimation.prior_mean, (2, 2)))
        np.testing.assert_array_equal(ctx.initial_headings, np.broadcast_to(pr.world.headings0, (2, 2)))
        assert ctx.criterion == "D"
