"""Tests of the closed loop, the random streams and the metrics (SPEC section 5).

Every recorded quantity is recomputed here from the recorded inputs with independent,
plain numpy code (own slant ranges, Jacobians, EKF), not with the package's helpers.
"""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from scipy import stats

from foxhunt import scenario, sim
from foxhunt.linalg import wrap_angle
from foxhunt.planning import criteria
from foxhunt.scenario_to_problem import problem_from_scenario
from foxhunt.sim import metrics

BASE = scenario.load_scenario("default").model_dump()


def make_problem(duration=60.0, three_uavs=False, **top):
    d = {**BASE, "duration": duration, **top}
    if "estimator" not in top:
        d["estimator"] = {**BASE["estimator"], "method": "ekf"}  # these tests reproduce the paper's EKF
    if three_uavs:
        # a third UAV at another altitude, an emitter above ground and process noise:
        # R is then 2x2 with correlated entries, and Q and z_e are exercised
        d["uav"] = BASE["uav"] + [{**BASE["uav"][0], "position": [4000.0, -500.0], "altitude": 700.0, "heading": 60.0}]
        d["emitter"] = {**BASE["emitter"], "altitude": 50.0}
        d["estimator"] = {"method": "ekf", "process_noise": 1.0}
    return problem_from_scenario(scenario.validate_scenario(d))


PROBLEMS = {"default": make_problem(), "three_uavs": make_problem(three_uavs=True)}


# --------------------------------------------------------------------------- independent model


def ranges(p, s, z_uav, z_e):
    """Slant ranges from emitter p (2,) to UAVs s (N, 2) at altitudes z_uav (N,)."""
    return np.sqrt(np.sum((p - s) ** 2, axis=-1) + (z_uav - z_e) ** 2)


def jac(p, s, z_uav, z_e):
    """Row j: (p - s^1)/r^1 - (p - s^j)/r^j (horizontal, slant range in the denominator)."""
    u = (p - s) / ranges(p, s, z_uav, z_e)[:, None]
    return u[0] - u[1:]


def noise_cov(pr):
    n = pr.n_uav
    return (pr.world.model.c * pr.world.model.sigma_toa) ** 2 * (np.eye(n - 1) + np.ones((n - 1, n - 1)))


# --------------------------------------------------------------------------- random streams


@pytest.mark.parametrize("method", ["ekf", "gsf"])
def test_batched_runs_are_bit_identical_to_single_runs(method):
    pr = make_problem(duration=120.0, estimator={"method": method})
    batch = sim.simulate(pr, "gradient", "D", list(range(10))).kept_trajectories()
    for m in range(10):
        one = sim.simulate(pr, "gradient", "D", [m]).kept_trajectories()
        for name, value in vars(batch).items():
            a, b = value[m], getattr(one, name)[0]
            same = np.array_equal(a, b, equal_nan=a.dtype.kind == "f")
            assert same, f"run {m}: {name} differs (max {np.nanmax(np.abs(np.asarray(a, float) - b))})"
    # and in any order / subset
    sub = sim.simulate(pr, "gradient", "D", [7, 2]).kept_trajectories()
    assert np.array_equal(sub.est, batch.est[[7, 2]]) and np.array_equal(sub.positions, batch.positions[[7, 2]])


@pytest.mark.parametrize("seed", [0, 12345])
def test_run_stream_is_the_mth_spawned_child(seed):
    children = np.random.SeedSequence(seed).spawn(7)
    for m in range(7):
        a = sim.run_stream(seed, m).standard_normal(50)
        b = np.random.default_rng(children[m]).standard_normal(50)
        assert np.array_equal(a, b)
    assert not np.array_equal(sim.run_stream(seed, 0).standard_normal(5), sim.run_stream(seed, 1).standard_normal(5))
    # toa_noise: n[k-1, i-1] = sigma_toa * rng_m.standard_normal((K, N))
    pr = make_problem(duration=20.0, seed=seed)
    noise = sim.toa_noise(pr, np.array([4, 0, 6]))
    for row, m in enumerate([4, 0, 6]):
        want = pr.world.model.sigma_toa * np.random.default_rng(children[m]).standard_normal((pr.steps, pr.n_uav))
        assert np.array_equal(noise[row], want)


def test_common_random_numbers_across_planners():
    pr = make_problem(duration=60.0)
    runs = np.arange(5)
    noise = sim.toa_noise(pr, runs)  # (M, K, N)
    want_resid = pr.world.model.c * (noise[..., :1] - noise[..., 1:])  # c (n^1 - n^j)
    results = {p: sim.simulate(pr, p, "D", runs).kept_trajectories() for p in ("gradient", "straight", "orbit")}
    for name, tr in results.items():
        # the measurement noise actually applied: z_k minus the true range differences at s_k
        r = np.array(
            [
                [
                    ranges(pr.world.truth, tr.positions[m, k], pr.world.fleet.altitude, pr.world.emitter_altitude)
                    for k in range(1, pr.steps + 1)
                ]
                for m in range(len(runs))
            ]
        )
        resid = tr.z[:, 1:] - (r[..., :1] - r[..., 1:])
        np.testing.assert_allclose(resid, want_resid, rtol=0, atol=1e-8, err_msg=name)
        assert np.all(np.isnan(tr.z[:, 0]))
    g, s = results["gradient"], results["straight"]
    assert not np.allclose(g.positions[:, -1], s.positions[:, -1])  # different paths, same noise
    for field in ("positions", "headings", "est", "cov", "bound"):
        for other in ("straight", "orbit"):
            assert np.array_equal(getattr(g, field)[:, 0], getattr(results[other], field)[:, 0]), field
    np.testing.assert_array_equal(g.positions[:, 0], np.broadcast_to(pr.world.positions0, (5, 2, 2)))
    np.testing.assert_array_equal(g.est[:, 0], np.broadcast_to(pr.estimation.prior_mean, (5, 2)))
    np.testing.assert_array_equal(g.cov[:, 0], np.broadcast_to(pr.estimation.prior_cov, (5, 2, 2)))


# --------------------------------------------------------------------------- recorded columns


@pytest.fixture(scope="module", params=list(PROBLEMS))
def run(request):
    pr = PROBLEMS[request.param]
    res = sim.simulate(pr, "gradient", "D", [0, 1, 2])
    return pr, res.kept_trajectories()


def test_motion_in_the_loop(run):
    pr, tr = run
    step = pr.world.fleet.step_length[:, None] * np.stack([np.cos(tr.headings[:, 1:]), np.sin(tr.headings[:, 1:])], -1)
    np.testing.assert_allclose(np.diff(tr.positions, axis=1), step, rtol=0, atol=1e-9)
    assert np.all(np.abs(wrap_angle(np.diff(tr.headings, axis=1))) <= pr.world.fleet.max_turn + 1e-12)
    np.testing.assert_allclose(pr.times, np.arange(pr.steps + 1) * pr.dt)


def test_bound_column_from_own_information(run):
    pr, tr = run
    r_inv = np.linalg.inv(noise_cov(pr))
    for m in range(tr.positions.shape[0]):
        info = np.linalg.inv(pr.estimation.prior_cov)
        for k in range(pr.steps + 1):
            if k:
                h = jac(pr.world.truth, tr.positions[m, k], pr.world.fleet.altitude, pr.world.emitter_altitude)
                info = info + h.T @ r_inv @ h
            want = np.sqrt(np.trace(np.linalg.inv(info)))
            np.testing.assert_allclose(tr.bound[m, k], want, rtol=1e-10, err_msg=f"run {m} step {k}")


def test_ekf_in_the_loop_reproduced_by_plain_numpy(run):
    pr, tr = run
    r = noise_cov(pr)
    q = pr.estimation.transition.covar(pr.dt)
    alt, z_e = pr.world.fleet.altitude, pr.world.emitter_altitude
    for m in range(tr.positions.shape[0]):
        x = pr.estimation.prior_mean.copy()
        p = pr.estimation.prior_cov.copy()
        for k in range(1, pr.steps + 1):
            p = p + q
            s_k = tr.positions[m, k]
            rr = ranges(x, s_k, alt, z_e)
            nu = tr.z[m, k] - (rr[0] - rr[1:])
            h = jac(x, s_k, alt, z_e)
            s_cov = h @ p @ h.T + r
            gain = np.linalg.solve(s_cov, h @ p).T
            x = x + gain @ nu
            a = np.eye(2) - gain @ h
            p = a @ p @ a.T + gain @ r @ gain.T
            p = 0.5 * (p + p.T)
            np.testing.assert_allclose(tr.est[m, k], x, rtol=1e-9, err_msg=f"run {m} step {k}")
            scale = np.trace(p)
            assert np.all(np.abs(tr.cov[m, k] - p) <= 1e-9 * scale), f"run {m} step {k}"
            np.testing.assert_allclose(tr.nis[m, k], nu @ np.linalg.solve(s_cov, nu), rtol=1e-6, atol=1e-9)


def test_recorded_criterion(run):
    pr, tr = run
    q = pr.estimation.transition.covar(pr.dt)
    cov_prior = tr.cov[:, :-1] + q
    for k in range(1, pr.steps + 1):
        want = criteria.criterion_value("D", cov_prior[:, k - 1], tr.est[:, k - 1], tr.positions[:, k], pr.world.model)
        np.testing.assert_allclose(tr.criterion[:, k], want, rtol=1e-12)
    assert np.all(np.isnan(tr.criterion[:, 0]))
    if pr.n_uav == 2:
        # closed form for N = 2 (rank-one update): det P+ = det P^- sigma^2 / (sigma^2 + H P^- H^T),
        # H at the previous estimate and the new positions
        sig2 = noise_cov(pr)[0, 0]
        for m in range(tr.positions.shape[0]):
            for k in range(1, pr.steps + 1):
                pm = cov_prior[m, k - 1]
                h = jac(tr.est[m, k - 1], tr.positions[m, k], pr.world.fleet.altitude, pr.world.emitter_altitude)[0]
                want = np.linalg.det(pm) * sig2 / (sig2 + h @ pm @ h)
                np.testing.assert_allclose(tr.criterion[m, k], want, rtol=1e-8)


# --------------------------------------------------------------------------- metrics


def direct_table(pr, tr):
    e = tr.est - pr.world.truth
    nees = np.einsum("mki,mkij,mkj->mk", e, np.linalg.inv(tr.cov), e)
    return {
        "k": np.arange(pr.steps + 1),
        "t": pr.times,
        "rmse": np.sqrt(np.mean(np.sum(e**2, axis=-1), axis=0)),
        "bound": np.sqrt(np.mean(tr.bound**2, axis=0)),
        "anees": np.mean(nees, axis=0) / 2.0,
        "mean_sqrt_trace_p": np.mean(np.sqrt(np.trace(tr.cov, axis1=-2, axis2=-1)), axis=0),
        "rejected": np.mean(tr.rejected, axis=0),
    }


def test_metric_sums_table_and_merge():
    pr = make_problem(duration=60.0)
    full = sim.simulate(pr, "gradient", "D", range(10))
    tab = full.sums.table(pr.dt)
    assert tuple(tab) == metrics.COLUMNS
    want = direct_table(pr, full.kept_trajectories())
    for col in metrics.COLUMNS:
        np.testing.assert_allclose(tab[col], want[col], rtol=1e-12, err_msg=col)
    assert full.sums.runs == 10 and full.runs == 10
    assert full.sums.infeasible == int(full.kept_trajectories().infeasible.sum())

    a = sim.simulate(pr, "gradient", "D", range(5), keep_trajectories=False)
    b = sim.simulate(pr, "gradient", "D", range(5, 10), keep_trajectories=False)
    assert a.trajectories is None
    with pytest.raises(ValueError, match=r"trajectories were not kept: simulate\(\.\.\., keep_trajectories=True\)"):
        a.kept_trajectories()
    assert full.kept_trajectories() is full.trajectories
    merged = a.sums.merge(b.sums)
    assert merged.runs == 10 and merged.infeasible == full.sums.infeasible
    for f in ("sq_error", "bound_tr", "nees", "sqrt_trace_p"):
        np.testing.assert_allclose(getattr(merged, f), getattr(full.sums, f), rtol=1e-12, err_msg=f)
    mt = merged.table(pr.dt)
    for col in metrics.COLUMNS:
        np.testing.assert_allclose(mt[col], tab[col], rtol=1e-12, err_msg=col)


def test_anees_interval():
    widths = []
    for m in (1, 10, 100, 1000):
        lo, hi = metrics.anees_interval(m)
        assert 0 < lo < 1 < hi
        widths.append(hi - lo)
    assert all(w1 > w2 for w1, w2 in itertools.pairwise(widths))
    lo95, hi95 = metrics.anees_interval(50)
    lo99, hi99 = metrics.anees_interval(50, level=0.99)
    assert lo99 < lo95 and hi99 > hi95
    # coverage for a consistent filter: errors ~ N(0, P), M = 50 runs, 20000 replications
    rng = np.random.default_rng(20)
    e = rng.standard_normal((20000, 50, 2))
    anees = np.mean(np.sum(e**2, axis=-1), axis=1) / 2.0  # P = I
    inside = np.mean((anees >= lo95) & (anees <= hi95))
    assert abs(inside - 0.95) < 0.01  # binomial sd 0.0015


def test_final_rmse_near_the_bound_on_the_default_scenario():
    """Regression guard, not a consistency claim: the EKF started from a 3 km prior with
    range-difference data is biased and overconfident early on and is not efficient, so
    its RMSE is not expected to attain the Bayesian bound; on the default scenario it
    ends about 1.58x above it (seeds 0-29, 200 runs each: mean 1.58, sd 0.062 between
    seeds, min 1.44, max 1.72; the delta-method sd of one seed's ratio from its runs'
    spread is 0.067). The window is that mean +- 4 sd. Seed 0 gives 1.55, so a bound or
    an RMSE reported 30 % off (1.19 or 2.02) fails, and so do R or J off by a factor 2.
    (Noise 30 % weaker than R says is not caught here: early on the error is set by the
    nonlinearity, not the noise; the efficient regime below, with a stated interval, is.)"""
    pr = make_problem(duration=300.0)
    res = sim.simulate(pr, "gradient", "D", range(200), keep_trajectories=False)
    tab = res.sums.table(pr.dt)
    rmse, bound = tab["rmse"][-1], tab["bound"][-1]
    assert 1.3 < rmse / bound < 1.85, (rmse, bound)
    assert rmse < 0.01 * tab["rmse"][0]  # and it did localize


def test_final_rmse_attains_the_bound_from_a_tight_prior():
    """Where the EKF is efficient it attains the bound: from a 100 m prior (its mean 100 m
    off the truth) the linearization error is far below the 4 m range-difference noise, and
    after 300 steps the data hold ~6000x the prior's information, so the final errors are
    e_m ~ N(0, J_m^-1) up to a bias below 0.1 m (against a bound of 1.3 m;
    the error ellipse has axes 0.35 m and 1.27 m).

    Then sum_m |e_m|^2 has mean sum_m t_m (t_m = tr J_m^-1, the run's bound^2) and
    variance 2 sum_m tr(J_m^-2) <= 2 sum_m t_m^2, at most that of (sum t_m) chi2_nu / nu
    with nu = (sum t_m)^2 / sum t_m^2 (= 400 here: the runs fly nearly the same path);
    equality is the one-degree-of-freedom case, an elongated error ellipse, which it
    nearly is (Satterthwaite's approximation). RMSE / bound must lie in the central 99.9 % interval of
    sqrt(chi2_nu / nu), [0.885, 1.118] for nu = 400 (seeds 0-19 gave 0.935-1.060, sd
    0.033; seed 0 gives 1.044). A bound or an RMSE 30 % off, a missing factor 2 in R or
    in J (a factor sqrt 2 in the ratio) fails."""
    pr = make_problem(duration=300.0, prior={**BASE["prior"], "std": 100.0, "mean": [5940.0, 8080.0]})
    res = sim.simulate(pr, "gradient", "D", range(400))
    tab = res.sums.table(pr.dt)
    ratio = tab["rmse"][-1] / tab["bound"][-1]
    t = res.kept_trajectories().bound[:, -1] ** 2
    nu = t.sum() ** 2 / np.sum(t**2)
    lo, hi = np.sqrt(stats.chi2.ppf([0.0005, 0.9995], nu) / nu)
    assert lo < ratio < hi, (ratio, lo, hi, nu)
    assert 0.87 < lo and hi < 1.13  # the interval is as narrow as stated (nu near 400)
