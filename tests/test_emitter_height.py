"""Unknown emitter height (estimators.height, [prior] altitude / altitude_std).

Against independent computations: the prior's moments for the nodes, the model with the emitter
moved instead of the UAVs for the node models, the plain filter for a bank of one node (and of a
vanishing prior std), finite differences of the model's range differences for g = dh/dz_e and of
R for the spread term, the batch Fisher information over [x, y, z_e] of a static geometry for the
bound, finite differences of the criterion for the planners' model, and the closed loop's
consistency with the height modelled and not.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from _numdiff import fd
from foxhunt import estimators
from foxhunt.estimators import height
from foxhunt.models.height_nuisance import HeightNuisanceModel, height_jacobian
from foxhunt.models.noisy_tdoa import NoisyTdoaModel
from foxhunt.models.tdoa import SPEED_OF_LIGHT as C
from foxhunt.models.tdoa import TdoaModel
from foxhunt.models.transition import RandomWalk
from foxhunt.planning import criteria, planners
from foxhunt.scenario import OMITTED_AT_DEFAULT, ScenarioError, load_scenario
from foxhunt.scenario_to_problem import problem_from_scenario
from foxhunt.sim import simulate

TRUE_HEIGHT = 500.0


def observable(std=300.0, altitude=0.0, alts=(300.0, 2500.0), method="gsf", **est):
    """The default scenario with the UAVs at two altitudes and the emitter at 500 m, the height prior
    N(altitude, std^2) (std 0: known, at `altitude`)."""
    sc = load_scenario("default")
    uav = [{**u.model_dump(), "altitude": a} for u, a in zip(sc.uav, alts)]
    return sc.with_overrides(
        emitter={"altitude": TRUE_HEIGHT},
        prior={"altitude": altitude, "altitude_std": std},
        uav=uav,
        estimator={"method": method, **est},
    )


# ------------------------------------------------------------------ nodes and node models


@pytest.mark.parametrize("q", [2, 3, 5, 9, 41, 101])
def test_nodes_reproduce_the_priors_moments(q):
    z, w = height.height_nodes(120.0, 300.0, q)
    assert z.shape == w.shape == (q,) and np.all(w > 0) and np.all(np.diff(z) > 0)
    np.testing.assert_allclose(np.sum(w), 1.0, rtol=1e-14)
    np.testing.assert_allclose(w @ z, 120.0, rtol=1e-13)
    np.testing.assert_allclose(w @ (z - 120.0) ** 2, 300.0**2, rtol=1e-12)
    if q >= 9:  # the Gaussian's kurtosis, to the grid's truncation
        np.testing.assert_allclose(w @ (z - 120.0) ** 4 / 300.0**4, 3.0, rtol=0.025)
    z1, w1 = height.height_nodes(120.0, 300.0, 1)
    assert z1.tolist() == [120.0] and w1.tolist() == [1.0]


@pytest.mark.parametrize("noisy", [False, True])
def test_node_model_is_the_emitter_at_the_node(noisy):
    """Shifting the UAVs' altitudes by -(z_q - zbar) gives the range differences, H and R of the
    emitter at z_q (they depend on z^i - z_e only)."""
    alt = np.array([300.0, 1200.0, 2500.0])
    base = NoisyTdoaModel(alt, 1e-8, 100.0, C, 3000.0, 2.0) if noisy else TdoaModel(alt, 1e-8, 100.0)
    rng = np.random.default_rng(1)
    m, nodes = 4, np.array([-400.0, 100.0, 700.0])
    p, s = rng.uniform(-5000, 5000, (m, 2)), rng.uniform(-5000, 5000, (m, 3, 2))
    for zq in nodes:
        lin = height.node_model(base, zq - 100.0).linearize(p, s)
        ref = (NoisyTdoaModel(alt, 1e-8, zq, C, 3000.0, 2.0) if noisy else TdoaModel(alt, 1e-8, zq)).linearize(p, s)
        np.testing.assert_allclose(lin.h, ref.h, rtol=1e-12)
        np.testing.assert_allclose(lin.jac, ref.jac, rtol=1e-10, atol=1e-14)
        np.testing.assert_allclose(
            np.broadcast_to(lin.noise, (m, 2, 2)), np.broadcast_to(ref.noise, (m, 2, 2)), rtol=1e-10
        )


def _steps(model, k=25, m=3, seed=2):
    rng = np.random.default_rng(seed)
    truth = np.array([6000.0, 8000.0])
    s = (
        np.cumsum(rng.normal(0, 40, (k, m, model.n_sensors, 2)), axis=0)
        + np.linspace(0, 2000, model.n_sensors)[:, None]
    )
    z = [model.predict(np.broadcast_to(truth, (m, 2)), s[i]) + rng.normal(0, 3.0, (m, model.dim)) for i in range(k)]
    return s, z


@pytest.mark.parametrize("method", ["ekf", "gsf", "ukf"])
def test_a_bank_of_one_node_is_the_plain_filter(method):
    model = TdoaModel(np.array([300.0, 2500.0]), 1e-8, 0.0)
    inner = estimators.get_estimator(method)
    bank = height.height_bank(inner, height.HeightPrior(0.0, 300.0, 1))
    params = inner.params()
    a = inner.init(np.array([5000.0, 5000.0]), 9e6 * np.eye(2), np.arange(3), 0, params)
    b = bank.init(np.array([5000.0, 5000.0]), 9e6 * np.eye(2), np.arange(3), 0, params)
    for s, z in zip(*_steps(model)):
        a, _ = inner.update(inner.predict(a, RandomWalk(), 1.0, params), z, s, model, params)
        b, _ = bank.update(bank.predict(b, RandomWalk(), 1.0, params), z, s, model, params)
    np.testing.assert_allclose(b.mean, a.mean, rtol=1e-12, atol=0)
    np.testing.assert_allclose(b.cov, a.cov, rtol=1e-12, atol=1e-12)


def test_a_vanishing_height_std_is_the_known_height_in_the_closed_loop():
    """altitude_std 1e-6 m, 41 nodes: the closed loop (gsf, gradient/D, the planners' R_eff too) gives
    the runs of the known height to 1e-6 m."""
    runs = np.arange(3)
    a = simulate(
        problem_from_scenario(observable(0.0, TRUE_HEIGHT).with_overrides(duration=60.0)), "gradient", "D", runs
    )
    b = simulate(
        problem_from_scenario(observable(1e-6, TRUE_HEIGHT).with_overrides(duration=60.0)), "gradient", "D", runs
    )
    np.testing.assert_allclose(b.kept_trajectories().est, a.kept_trajectories().est, rtol=0, atol=1e-6)
    np.testing.assert_allclose(b.kept_trajectories().positions, a.kept_trajectories().positions, rtol=0, atol=1e-6)
    assert b.height is not None
    np.testing.assert_allclose(b.height["mean"], TRUE_HEIGHT, atol=1e-5)


def test_the_bank_is_batch_independent():
    pr = problem_from_scenario(observable().with_overrides(duration=40.0))
    all_ = simulate(pr, "gradient", "D", np.arange(5))
    sub = simulate(pr, "gradient", "D", np.array([3, 1]))
    np.testing.assert_array_equal(sub.kept_trajectories().est, all_.kept_trajectories().est[[3, 1]])
    assert sub.height is not None and all_.height is not None
    np.testing.assert_array_equal(sub.height["mean"], all_.height["mean"][[3, 1]])


@pytest.mark.parametrize("method", ["ekf", "iekf", "ukf", "pf"])
def test_every_registered_estimator_runs_in_the_bank(method):
    """From a prior near the truth (the EKF's start), 20 s: the bank of any estimator gives finite
    moments and a height posterior that has moved from its prior."""
    sc = observable(method=method, height_nodes=9, particles=500).with_overrides(
        duration=20.0, prior={"mean": [6050.0, 8050.0], "std": 100.0}
    )
    res = simulate(problem_from_scenario(sc), "gradient", "D", np.arange(2))
    assert res.height is not None
    assert np.all(np.isfinite(res.kept_trajectories().est)) and np.all(np.isfinite(res.height["std"]))
    assert np.all(res.height["std"] < 0.5 * 300.0)


# ------------------------------------------------------------------ the bound


def test_height_jacobian_matches_finite_differences():
    rng = np.random.default_rng(4)
    alt = np.array([300.0, 1200.0, 2500.0])
    p, s = rng.uniform(-5000, 5000, (5, 2)), rng.uniform(-5000, 5000, (5, 3, 2))
    g = height_jacobian(p, s, alt, 150.0)
    num = (TdoaModel(alt, 1e-8, 150.0 + 1e-3).predict(p, s) - TdoaModel(alt, 1e-8, 150.0 - 1e-3).predict(p, s)) / 2e-3
    np.testing.assert_allclose(g, num, rtol=1e-6, atol=1e-10)


def test_noisy_models_height_spread_term_matches_finite_differences_of_r():
    """full_information's dR/dz_e for a range-dependent R against central differences of R in z_e:
    the information 1/2 tr(R^-1 dR/dz R^-1 dR/dz) of the spread."""
    alt = np.array([300.0, 2500.0, 900.0])
    rng = np.random.default_rng(5)
    p, s = rng.uniform(-3000, 3000, (4, 2)), rng.uniform(-3000, 3000, (4, 3, 2))

    def mk(ze):
        return NoisyTdoaModel(alt, 1e-8, ze, C, 2000.0, 2.0)

    model = mk(80.0)
    lin = model.linearize(p, s)
    info = height.full_information(model, lin, p, s)
    dr = (mk(80.0 + 1e-2).noise_cov(p, s) - mk(80.0 - 1e-2).noise_cov(p, s)) / 2e-2
    a = np.linalg.solve(lin.noise, dr)
    g = height_jacobian(p, s, alt, 80.0)
    want_zz = np.einsum("mi,mij,mj->m", g, np.linalg.inv(lin.noise), g) + 0.5 * np.einsum("mij,mji->m", a, a)
    np.testing.assert_allclose(info[:, 2, 2], want_zz, rtol=1e-6)
    np.testing.assert_allclose(
        info[:, :2, :2],
        height.full_information(TdoaModel(alt, 1e-8, 80.0), lin, p, s)[:, :2, :2]
        + 0.5 * np.einsum("maij,mbji->mab", *[np.linalg.solve(lin.noise[:, None], model.noise_jacobian(lin))] * 2),
        rtol=1e-10,
    )


def test_the_bound_is_the_batch_schur_complement_and_above_the_known_height_bound():
    """A static geometry: the recursion's horizontal information against the batch Fisher information
    over [x, y, z_e] of all K measurements at once (finite-difference Jacobians of h, R block-diagonal,
    the prior blockdiag(P_0^-1, sigma_z^-2)), inverted and its horizontal block inverted back; the
    height's bound the batch's (J^-1)_zz; and the horizontal bound at least the known height's."""
    alt = np.array([300.0, 2500.0, 1200.0])
    model = TdoaModel(alt, 1e-8, 500.0)
    truth = np.array([[6000.0, 8000.0]])
    k, sz, p0 = 12, 300.0, 9e6 * np.eye(2)
    s_all = np.stack([np.array([[0.0, 0.0], [2000.0, 0.0], [1000.0, 3000.0]]) + 150.0 * i for i in range(k)])[:, None]
    rec = height.HeightBound(model, p0, sz, 1)
    known = np.linalg.inv(p0)[None]
    for s in s_all:
        lin = model.linearize(truth, s)
        info = rec.step(lin, truth, s)
        known = known + lin.jac[0].T @ np.linalg.inv(lin.noise) @ lin.jac[0]

    def h3(x):  # x (1, 3): [x, y, z_e] -> all K measurements (1, K m)
        return np.concatenate([TdoaModel(alt, 1e-8, x[0, 2]).predict(x[:, :2], s) for s in s_all], axis=-1)

    x0 = np.array([[6000.0, 8000.0, 500.0]])
    g = np.stack(fd(h3, x0, 1e-3), axis=-1)[0]  # (K m, 3)
    r = np.kron(np.eye(k), model.noise_cov())
    j = g.T @ np.linalg.solve(r, g)
    j[:2, :2] += np.linalg.inv(p0)
    j[2, 2] += sz**-2
    cov = np.linalg.inv(j)
    np.testing.assert_allclose(info[0], np.linalg.inv(cov[:2, :2]), rtol=1e-6)
    np.testing.assert_allclose(height.height_bound(rec.info3)[0], np.sqrt(cov[2, 2]), rtol=1e-6)
    assert np.trace(np.linalg.inv(info[0])) >= np.trace(np.linalg.inv(known[0]))
    assert np.trace(np.linalg.inv(info[0])) > 1.05 * np.trace(np.linalg.inv(known[0]))  # the height costs here


def _height_bound_ratio(alts, truth_xy=(6000.0, 8000.0)):
    model = TdoaModel(np.array(alts), 1e-8, 0.0)
    truth = np.array([truth_xy])
    rec = height.HeightBound(model, 9e6 * np.eye(2), 300.0, 1)
    for i in range(300):  # the UAVs fly east 40 m/s, 300 s
        s = np.array([[[40.0 * i, 0.0], [2000.0 + 40.0 * i, 0.0]]])
        rec.step(model.linearize(truth, s), truth, s)
    return height.height_bound(rec.info3)[0] / 300.0, rec.info3


def test_the_height_is_unobservable_at_one_altitude_far_away_and_said_so():
    ratio, info3 = _height_bound_ratio((1000.0, 1000.0))
    assert ratio > height.UNOBSERVABLE
    assert "not observable" in str(height.height_observability(height.height_bound(info3), 300.0))
    ratio_obs, info_obs = _height_bound_ratio((300.0, 2500.0))
    assert ratio_obs < 0.05 and height.height_observability(height.height_bound(info_obs), 300.0) is None


# ------------------------------------------------------------------ the planners' model


@pytest.mark.parametrize("name", ["D", "A"])
@pytest.mark.parametrize("noisy", [False, True])
def test_planning_models_criterion_gradient_matches_finite_differences(name, noisy):
    alt = np.array([300.0, 2500.0, 1200.0])
    base = NoisyTdoaModel(alt, 1e-8, 0.0, C, 3000.0, 2.0) if noisy else TdoaModel(alt, 1e-8, 0.0)
    rng = np.random.default_rng(7)
    m = 4
    var = rng.uniform(100.0, 9e4, m)
    model = HeightNuisanceModel(base, var)
    a = rng.normal(size=(m, 2, 2))
    p_prior = a @ np.swapaxes(a, -1, -2) * 1e4 + 1e3 * np.eye(2)
    p_hat, s = rng.uniform(4000, 8000, (m, 2)), rng.uniform(-3000, 3000, (m, 3, 2))
    _, grad = criteria.criterion_gradient(name, p_prior, p_hat, s, model)
    num = np.stack(fd(lambda x: criteria.criterion_value(name, p_prior, p_hat, x, model), s, 1e-2), axis=-1).reshape(
        grad.shape
    )
    np.testing.assert_allclose(grad, num, rtol=1e-5, atol=1e-9 * np.max(np.abs(num)))
    # the Schur complement of the 3x3 predicted information with the height prior var
    lin = base.linearize(p_hat, s)
    g = height_jacobian(p_hat, s, alt, 0.0)
    j = np.zeros((m, 3, 3))
    r_inv = np.linalg.inv(lin.noise)
    gg = np.concatenate([lin.jac, g[..., None]], axis=-1)
    j = np.swapaxes(gg, -1, -2) @ r_inv @ gg
    j[:, :2, :2] += np.linalg.inv(p_prior)
    j[:, 2, 2] += 1.0 / var
    np.testing.assert_allclose(
        criteria.predicted_posterior(p_prior, p_hat, s, model), np.linalg.inv(j)[:, :2, :2], rtol=1e-8
    )


@pytest.mark.parametrize("planner", ["gradient", "search", "horizon", "mission", "orbit"])
def test_the_planners_take_the_height_model(planner, monkeypatch):
    """Every step, the planner's model is the height nuisance model over the filter's, with each run's
    height posterior variance (mission: the prior's), and its predicted posterior is wider than the
    known-height model's at the same state."""
    seen = []
    orig = planners.PLANNERS[planner]

    def spy(state, ctx):
        seen.append((state, ctx.model))
        return orig.fn(state, ctx)

    monkeypatch.setitem(planners.PLANNERS, planner, dataclasses.replace(orig, fn=spy))
    sc = observable(height_nodes=9).with_overrides(duration=6.0)
    res = simulate(problem_from_scenario(sc), planner, "D", np.arange(2))
    assert np.all(np.isfinite(res.kept_trajectories().positions)) and len(seen) >= 5
    for k, (state, model) in enumerate(seen):
        assert isinstance(model, HeightNuisanceModel), k
        var = np.broadcast_to(model.height_var, (2,))
        if planner in height.SHARED_MODEL_PLANNERS:
            np.testing.assert_array_equal(var, 300.0**2)
        else:
            assert np.all((var > 0.0) & (var <= 300.0**2 * (1 + 1e-12))), (k, var)
            assert k == 0 or np.all(var < 300.0**2), (k, var)  # the runs learn the height
        s = state.positions + 100.0 * np.array([[1.0, 0.0], [0.0, 1.0]])  # candidate next positions
        wide = criteria.predicted_posterior(state.cov_prior, state.estimate, s, model)
        known = criteria.predicted_posterior(state.cov_prior, state.estimate, s, model.base)
        assert np.all(np.linalg.det(wide) > np.linalg.det(known) * (1 + 1e-9)), k


# ------------------------------------------------------------------ the closed loop

RUNS = 20


def test_the_modelled_height_is_consistent_and_found_and_the_unmodelled_one_is_not():
    """gsf, gradient/D, 20 runs (seed 0), UAVs at 300 m and 2500 m, the emitter at 500 m, the prior
    N(0, 300^2): the final ANEES within [0.6, 1.6] (chi2(40)/40's 95 % interval is [0.60, 1.48]), the
    RMSE within 25 % of the bound, the height's posterior within 3 std of the truth in every run and
    its std within 25 % of its bound. The height known but wrong (0 m, altitude_std = 0): the
    filter is biased, ANEES > 100 and the RMSE over 30 times the bound."""
    pr = problem_from_scenario(observable())
    res = simulate(pr, "gradient", "D", np.arange(RUNS), keep_trajectories=False)
    tab = res.sums.table(pr.dt)
    assert 0.6 < tab["anees"][-1] < 1.6
    assert abs(tab["rmse"][-1] / tab["bound"][-1] - 1.0) < 0.25
    assert res.height is not None
    err = res.height["mean"] - TRUE_HEIGHT
    assert np.all(np.abs(err) < 3.0 * res.height["std"])
    assert abs(np.mean(res.height["std"]) / np.mean(res.height["bound"]) - 1.0) < 0.25
    assert res.height["warning"] is None
    wrong = simulate(
        problem_from_scenario(observable(0.0, 0.0)), "gradient", "D", np.arange(RUNS), keep_trajectories=False
    )
    tw = wrong.sums.table(pr.dt)
    assert tw["anees"][-1] > 100.0 and tw["rmse"][-1] > 30.0 * tw["bound"][-1]
    assert wrong.height is None


def test_the_loop_warns_where_the_height_is_not_observable():
    """Both UAVs at the emitter's altitude: g = 0 at the truth (the ranges depend on (z^i - z_e)^2, the
    same for z_e and its mirror 2 z^i - z_e), the height's bound stays at its prior std."""
    sc = observable(alts=(TRUE_HEIGHT, TRUE_HEIGHT), height_nodes=9).with_overrides(duration=100.0)
    res = simulate(problem_from_scenario(sc), "gradient", "D", np.arange(2), keep_trajectories=False)
    assert res.height is not None
    assert "not observable" in res.height["warning"]
    assert np.all(res.height["bound"] > 0.9 * 300.0)


# ------------------------------------------------------------------ the scenario


def test_absent_keys_leave_the_problem_and_the_resolved_scenario_as_before():
    sc = load_scenario("default")
    pr = problem_from_scenario(sc)
    assert pr.estimation.height is None and pr.estimation.model is None
    d = sc.to_dict()
    assert not {"altitude", "altitude_std"} & set(d["prior"]) and "height_nodes" not in d["estimator"]
    assert {"altitude", "altitude_std"} <= set(OMITTED_AT_DEFAULT["prior"])
    # the prior at the emitter's own altitude and std 0 is the known height
    same = sc.with_overrides(prior={"altitude": sc.emitter.altitude})
    assert problem_from_scenario(same).estimation.model is None
    sc2 = observable()
    assert sc2.with_overrides() == sc2 and sc2.to_dict()["prior"]["altitude_std"] == 300.0
    pr2 = problem_from_scenario(sc2)
    assert pr2.estimation.height == height.HeightPrior(0.0, 300.0, height.DEFAULT_NODES)
    fmodel = pr2.estimation.model_of(pr2.world)
    assert isinstance(fmodel, TdoaModel)
    assert fmodel.emitter_altitude == 0.0 and pr2.world.model.emitter_altitude == TRUE_HEIGHT


@pytest.mark.parametrize(
    ("over", "key"),
    [
        ({"prior": {"altitude_std": -1.0}}, "prior.altitude_std"),
        ({"prior": {"altitude": 1e6}}, "prior.altitude"),
        ({"prior": {"altitude": "high"}}, "prior.altitude"),
        ({"estimator": {"height_nodes": 0}}, "estimator.height_nodes"),
        ({"prior": {"altitude_std": 10.0}, "reference": {"position": [0.0, 0.0]}}, "prior.altitude_std"),
        (
            {
                "prior": {"altitude_std": 10.0},
                "measurement": {"clock_offset_std": 1e-9, "sigma_toa": 1e-8},
                "estimator": {"model_clock_offsets": False},
            },
            "prior.altitude_std",
        ),
    ],
)
def test_bad_values_name_the_key(over, key):
    with pytest.raises(ScenarioError) as exc:
        load_scenario("default").with_overrides(**over)
    msg = str(exc.value)
    assert "\n" not in msg and f": {key}: " in msg


def test_position_errors_with_an_unknown_height_are_refused():
    sc = load_scenario("default")
    uav = [{**u.model_dump(), "position_std": 2.0} for u in sc.uav]
    with pytest.raises(ScenarioError, match=r": prior\.altitude_std: .*\[\[uav\]\] position errors"):
        sc.with_overrides(prior={"altitude_std": 50.0}, uav=uav)


def test_montecarlo_and_run_report_the_height_and_warn(tmp_path):
    """`foxhunt montecarlo` (chunks of 1 run: the chunks' heights merged) and `foxhunt run` write the height's
    figures into summary.json and print the warning where the height is not observable."""
    import json

    from _flight import invoke

    scen = tmp_path / "h.toml"
    scen.write_text(
        "duration = 40.0\ndt = 1.0\n[emitter]\nposition = [6000.0, 8000.0]\naltitude = 1000.0\n"
        "[prior]\nmean = [5000.0, 5000.0]\nstd = 3000.0\naltitude = 1000.0\naltitude_std = 300.0\n"
        "[measurement]\nsigma_toa = 1e-8\n[estimator]\nheight_nodes = 9\n"
        "[[uav]]\nposition = [0.0, 0.0]\naltitude = 1000.0\n[[uav]]\nposition = [2000.0, 0.0]\naltitude = 1000.0\n"
    )
    code, _, err = invoke(
        ["montecarlo", str(scen), "--runs", "2", "--chunk-size", "1", "--out", str(tmp_path / "mc"), "--no-progress"]
    )
    assert code == 0, err
    assert "warning" in err and "not observable" in err
    rows = json.loads((tmp_path / "mc" / "summary.json").read_text())
    row = rows["configs"][0]
    assert "not observable" in row["height_warning"] and row["final_height_bound"] > 0.9 * 300.0
    code, _, err = invoke(["run", str(scen), "--out", str(tmp_path / "run")])
    assert code == 0, err
    assert "not observable" in err
    summ = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert summ["final_height_bound"] > 0.9 * 300.0 and "not observable" in summ["height_warning"]


def test_the_loop_plans_with_each_runs_height_posterior():
    """plan_step hands the planners R_eff with each run's height posterior variance (mission and
    clairvoyant: the prior's), and the predicted covariance is then larger than the known height's."""

    from foxhunt.planning import planners
    from foxhunt.sim.loop import plan_context, plan_step

    pr = problem_from_scenario(observable(height_nodes=9))
    filt, params, prior = pr.estimation.estimator(), pr.estimation.params, pr.estimation.height
    assert prior is not None
    state = filt.init(pr.estimation.prior_mean, pr.estimation.prior_cov, np.arange(3), 0, params)
    nodes, _ = prior.grid()  # three runs' likelihoods of the height: N(200, 20^2), N(200, 100^2), flat
    state = state._replace(log_lik=-0.5 * ((nodes - 200.0) / np.array([[20.0], [100.0], [1e9]])) ** 2)
    want = filt.predict(state, RandomWalk(), 1.0, params).height_var
    assert want[0] < want[1] < want[2]
    ctx = plan_context(pr, "D", np.zeros((3, 2)))
    seen = []

    def spy(ps, c):
        seen.append(c.model)
        return np.zeros((3, 2))

    s0, psi0 = np.broadcast_to(pr.world.positions0, (3, 2, 2)).copy(), np.zeros((3, 2))
    plan_step(pr, planners.Planner("gradient", spy, True), ctx, filt, params, state, 1, s0, psi0)
    plan_step(pr, planners.Planner("mission", spy, True), ctx, filt, params, state, 1, s0, psi0)
    np.testing.assert_array_equal(seen[0].height_var, want)
    assert float(seen[1].height_var) == 300.0**2 and seen[0].base is ctx.model
    model = seen[0]
    again = height.planning_model(model, state, "mission", prior)
    assert again.base is ctx.model and float(again.height_var) == 300.0**2
    p_hat = np.broadcast_to([6000.0, 8000.0], (3, 2))
    s = np.broadcast_to([[0.0, 0.0], [2000.0, 0.0]], (3, 2, 2))
    p0 = np.broadcast_to(1e4 * np.eye(2), (3, 2, 2))
    known = criteria.criterion_value("D", p0, p_hat, s, ctx.model)
    unknown = criteria.criterion_value("D", p0, p_hat, s, model)
    assert np.all(unknown > known) and unknown[2] > unknown[1] > unknown[0]
