"""The contract every registered measurement model and estimator passes (one closed form against every
implementation, as Stone Soup's updater tests run one against every updater).

Measurement models (`foxhunt.models.MEASUREMENT_MODELS`; each needs an example in MODEL_EXAMPLES,
and the suite fails until it has one): the Jacobian and the vector-Jacobian product against central
differences, slicing by runs and by sensors, residual(h, h) = 0 and the mean in measurement space,
linearize agreeing with predict / jacobian / noise_cov, measure without errors = predict.

Estimators (`foxhunt.estimators.ESTIMATORS`): on a linear-Gaussian toy (tests/_toy_models.LinearModel
and a random walk at varying dt) each Gaussian filter equals the Kalman filter to 1e-10, the
Gaussian-sum filter to its prior grid's approximation and the particle filter to its Monte Carlo
error (ESTIMATOR_TOLERANCES); with the constant-velocity transition (a 4-D state) the same, and on
simulated TDOA of a moving emitter the estimate is consistent (NEES in its chi-square band).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import pytest
from scipy import stats

from _numdiff import fd
from _toy_models import BearingModel, ConstantVelocity, LinearModel
from foxhunt import estimators
from foxhunt.models import MEASUREMENT_MODELS, RandomWalk, TdoaModel, on_state
from foxhunt.models.base import MeasurementModel
from foxhunt.models.height_nuisance import HeightNuisanceModel
from foxhunt.models.noisy_tdoa import CalibratedTdoaModel, NoisyTdoaModel, as_calibrated
from foxhunt.models.report import ReportError, SensorReport, measurement
from foxhunt.models.transition import TransitionModel

M, N = 3, 3  # runs, sensors of the examples
RNG = np.random.default_rng(20240611)
P = np.array([5000.0, 6000.0]) + RNG.normal(0.0, 800.0, (M, 2))  # emitter positions (M, 2) [m]
S = np.array([[0.0, 0.0], [9000.0, 1000.0], [3000.0, 10000.0]]) + RNG.normal(0.0, 500.0, (M, N, 2))  # (M, N, 2)
ALT = np.array([900.0, 1200.0, 700.0]) + RNG.normal(0.0, 50.0, (M, N))  # per-run altitudes (M, N) [m]


def _noisy_example(idx: np.ndarray) -> NoisyTdoaModel:
    return NoisyTdoaModel(ALT[:, idx], 2e-8, 40.0, 299_792_458.0, 3000.0, 2.5, np.array([25.0, 4.0, 100.0])[idx])


# name -> example(idx): the model of the sensors idx (built from scratch), per-run fields where it has them
MODEL_EXAMPLES: dict[str, Callable[[np.ndarray], MeasurementModel]] = {
    "tdoa": lambda idx: TdoaModel(ALT[:, idx], 1e-8, 40.0),
    "noisy_tdoa": _noisy_example,
    "calibrated_tdoa": lambda idx: as_calibrated(_noisy_example(idx), np.array([-2000.0, 3000.0]), 150.0, 1.5e-8),
    "height_nuisance": lambda idx: HeightNuisanceModel(
        TdoaModel(ALT[:, idx], 1e-8, 40.0), np.array([400.0, 90.0, 2500.0])
    ),
    "toy_linear": lambda idx: LinearModel(np.array([4.0, 9.0, 1.0])[idx]),
    "toy_bearing": lambda idx: BearingModel(np.array([0.01, 0.02, 0.005])[idx]),
}
ALL = np.arange(N)


def test_every_registered_model_has_an_example():
    missing = sorted(set(MEASUREMENT_MODELS) - set(MODEL_EXAMPLES))
    assert not missing, f"registered measurement model(s) {missing}: add an example to MODEL_EXAMPLES"
    for name, example in MODEL_EXAMPLES.items():
        assert type(example(ALL)) is MEASUREMENT_MODELS[name], name


def _stack_fd(fun, x, step, shape):
    """Central differences of fun (values (M, *a)) w.r.t. x (M, *b) -> (M, *a, *b)."""
    cols = fd(fun, x, step)
    return np.stack(cols, axis=-1).reshape(cols[0].shape + shape)


@pytest.mark.parametrize("name", list(MODEL_EXAMPLES))
def test_jacobian_and_linearize_agree_with_predict(name):
    model = MODEL_EXAMPLES[name](ALL)
    h = model.predict(P, S)
    assert h.shape == (M, model.dim)
    want = _stack_fd(lambda p: model.residual(model.predict(p, S), h), P, 0.01, (2,))  # residual: angles wrap
    jac = model.jacobian(P, S)
    scale = np.abs(jac).max()
    np.testing.assert_allclose(jac, want, rtol=0, atol=1e-7 * scale)
    lin = model.linearize(P, S)
    np.testing.assert_array_equal(lin.h, h)
    np.testing.assert_allclose(lin.jac, jac, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(
        np.broadcast_to(lin.noise, (M, model.dim, model.dim)),
        np.broadcast_to(model.noise_cov(P, S), (M, model.dim, model.dim)),
        rtol=1e-12,
    )


@pytest.mark.parametrize("name", list(MODEL_EXAMPLES))
def test_position_vjp_is_the_derivative_of_h_and_r_with_the_sensors(name):
    """dF/ds for F = <G_H, H(p, s)> + <G_R, R(p, s)> (G_R only where R depends on the geometry)."""
    model = MODEL_EXAMPLES[name](ALL)
    m = model.dim
    g_jac = RNG.normal(size=(M, m, 2))
    g_noise = None if model.constant_noise else RNG.normal(size=(M, m, m))

    def f(s):
        lin = model.linearize(P, s)
        out = np.sum(g_jac * lin.jac, axis=(-2, -1))
        if g_noise is not None:
            out = out + np.sum(g_noise * np.broadcast_to(lin.noise, (M, m, m)), axis=(-2, -1))
        return out

    want = _stack_fd(f, S, 0.01, (N, 2))
    got = model.position_vjp(model.linearize(P, S), g_jac, g_noise)
    assert got.shape == (M, N, 2)
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-6 * max(np.abs(want).max(), 1e-300))


@pytest.mark.parametrize("name", list(MODEL_EXAMPLES))
def test_noise_jacobian_is_the_derivative_of_r_with_the_emitter(name):
    """noise_jacobian = dR/dp by central differences; None only for a model whose R does not depend on p."""
    model = MODEL_EXAMPLES[name](ALL)
    m = model.dim
    got = model.noise_jacobian(model.linearize(P, S))
    want = np.moveaxis(_stack_fd(lambda p: np.broadcast_to(model.noise_cov(p, S), (M, m, m)), P, 0.01, (2,)), -1, 1)
    if got is None:
        np.testing.assert_array_equal(want, 0.0)
        return
    assert got.shape == (M, 2, m, m)
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-6 * max(np.abs(want).max(), 1e-300))


@pytest.mark.parametrize("name", ["tdoa", "noisy_tdoa", "calibrated_tdoa", "height_nuisance"])
def test_a_report_of_some_sensors_is_the_model_of_those_sensors(name):
    """models.report: TOAs of sensors 0 and 2 (1 did not hear: NaN), reported altitudes and, for a
    calibrated model, the reference's TOAs give z = h + the TOAs' errors' differences (calibrated: the
    offsets cancel) and the model of sensors [0, 2] at those altitudes (its R, its h)."""
    model = MODEL_EXAMPLES[name](ALL).runs(np.array([0]))  # one run, (1, N) altitudes
    p, s = P[:1], S[:1]
    heard, alt = np.array([0, 2]), np.array([950.0, 650.0])
    sub = MODEL_EXAMPLES[name](heard).runs(np.array([0])).at_altitudes(alt)
    c = 299_792_458.0
    r = np.sqrt(np.sum((p[:, None, :] - s) ** 2, axis=-1) + (np.array([950.0, 0.0, 650.0]) - 40.0) ** 2)
    offsets = np.array([[2e-7, 0.0, -1e-7]])  # receiver clock offsets [s]
    toa = r / c + offsets
    toa[0, 1] = np.nan
    ref_toa = None
    if model.calibrated:
        assert isinstance(model, CalibratedTdoaModel)
        r_ref = np.sqrt(
            np.sum((model.reference_position - s) ** 2, axis=-1)
            + (np.array([950.0, 0.0, 650.0]) - model.reference_altitude) ** 2
        )
        ref_toa = r_ref / c + offsets
    meas = measurement(model, SensorReport(s, toa, np.array([950.0, 0.0, 650.0]), ref_toa))
    np.testing.assert_array_equal(meas.sensors, heard)
    np.testing.assert_array_equal(meas.s, s[:, heard])
    want = sub.predict(p, s[:, heard]) + (0.0 if model.calibrated else c * (offsets[:, :1] - offsets[:, 2:]))
    np.testing.assert_allclose(meas.z, want, rtol=0, atol=1e-6)
    np.testing.assert_allclose(meas.model.noise_cov(p, s[:, heard]), sub.noise_cov(p, s[:, heard]), rtol=1e-12)
    if model.calibrated:
        with pytest.raises(ReportError) as exc:
            measurement(model, SensorReport(s, toa))
        assert exc.value.field == "reference"


@pytest.mark.parametrize("name", list(MODEL_EXAMPLES))
def test_slicing_by_runs_and_by_sensors(name):
    model = MODEL_EXAMPLES[name](ALL)
    runs = np.array([2, 0])
    sub = model.runs(runs)
    np.testing.assert_array_equal(sub.predict(P[runs], S[runs]), model.predict(P, S)[runs])
    np.testing.assert_array_equal(sub.linearize(P[runs], S[runs]).jac, model.linearize(P, S).jac[runs])
    r_all = np.broadcast_to(model.noise_cov(P, S), (M, model.dim, model.dim))
    np.testing.assert_allclose(
        np.broadcast_to(sub.noise_cov(P[runs], S[runs]), (2, model.dim, model.dim)), r_all[runs], rtol=1e-13
    )
    for idx in (np.array([0, 2]), np.array([2, 0, 1])):
        got, built = model.sensors(idx), MODEL_EXAMPLES[name](idx)
        assert got.n_sensors == len(idx) and got.dim == built.dim
        s = S[:, idx]
        np.testing.assert_array_equal(got.predict(P, s), built.predict(P, s))
        np.testing.assert_array_equal(got.jacobian(P, s), built.jacobian(P, s))
        np.testing.assert_array_equal(got.noise_cov(P, s), built.noise_cov(P, s))
        np.testing.assert_array_equal(
            np.broadcast_to(got.error_std(P, s), (M, len(idx))), np.broadcast_to(built.error_std(P, s), (M, len(idx)))
        )


@pytest.mark.parametrize("name", list(MODEL_EXAMPLES))
def test_residual_and_the_mean_in_measurement_space(name):
    """residual(h, h) = 0; the mean of copies of h is h; near h the mean moves with the weighted mean
    of the residuals (statistical linearization's z_bar, to second order in the spread)."""
    model = MODEL_EXAMPLES[name](ALL)
    h = model.predict(P, S)
    np.testing.assert_array_equal(model.residual(h, h), 0.0)
    w = np.array([0.1, 0.5, 0.15, 0.25])
    copies = np.broadcast_to(h[:, None, :], (M, 4, model.dim))
    np.testing.assert_allclose(
        model.residual(model.measurement_mean(copies, w), h), 0.0, atol=1e-12 * (1 + np.abs(h).max())
    )
    eps = 1e-5 * (1.0 + np.abs(h).max())
    # spread about h taken through the model (for angles: across +-pi when h is near it)
    spread = np.stack([model.predict(P + eps * RNG.normal(size=(M, 2)) * 1e3, S) for _ in range(4)], axis=1)
    mean = model.measurement_mean(spread, w)
    want = np.einsum("j,mjk->mk", w, model.residual(spread, h[:, None, :]))
    np.testing.assert_allclose(model.residual(mean, h), want, rtol=0, atol=1e-6 * np.abs(want).max())
    z, _ = model.measure(P, S, np.zeros((M, N) if name != "toy_linear" else (M, N, 2)))
    np.testing.assert_allclose(model.residual(z, model.predict(P, S)), 0.0, atol=1e-9)
    assert model.impossible(z, S).shape == (M,) and not model.impossible(z, S).any()


def test_bearing_mean_across_the_cut():
    """The circular mean of bearings either side of +-pi is pi, not 0 (the seam statistical linearization uses)."""
    model = BearingModel(np.array([0.01]))
    h = np.array([[[np.pi - 0.01], [-np.pi + 0.01]]])
    mean = model.measurement_mean(h, np.array([0.5, 0.5]))
    np.testing.assert_allclose(np.abs(mean), np.pi, atol=1e-12)


# ------------------------------------------------------------------ estimators against the Kalman filter

# Tolerances of the estimators whose state is not one Gaussian (a new kind needs an entry):
# gsf: its prior is a grid of Gaussians out to 3.5 prior standard deviations (mixture.prior_split),
# whose mixture matches the prior's moments only to the grid's truncation, so its posterior does
# the Kalman filter's to that (measured here: 5e-6 of a posterior std on the mean, 1e-6 on the std);
# pf: the Monte Carlo error of 2000 regularized particles (measured here: 0.05 and 0.12 posterior std
# on the mean, random walk and constant velocity; 4 % and 10 % on the std).
ESTIMATOR_TOLERANCES = {"gsf": (1e-4, 1e-4), "pf": (0.25, 0.25)}  # (mean [posterior std], std [relative])


def kalman_filter(mean, cov, steps, transition):
    """The textbook Kalman filter over steps [(dt, z (M, m), s (M, N, 2), model)] -> (mean, cov) per step."""
    out = []
    for dt, z, s, model in steps:
        f, q = transition.matrix(dt), transition.covar(dt)
        mean, cov = mean @ f.T, f @ cov @ f.T + q
        lin = on_state(model, mean.shape[-1]).linearize(mean, s)  # H = [H_position, 0]
        h = lin.jac
        s_cov = h @ cov @ np.swapaxes(h, -1, -2) + lin.noise
        gain = cov @ np.swapaxes(h, -1, -2) @ np.linalg.inv(s_cov)
        mean = mean + (gain @ model.residual(z, lin.h)[..., None])[..., 0]
        cov = cov - gain @ s_cov @ np.swapaxes(gain, -1, -2)
        out.append((mean, cov))
    return out


def linear_steps(transition, truth, runs, seed):
    """Measurements of LinearModel (two sensors, m = 4) of a truth moved by transition at dt 0.5, 1, 2, 1 s."""
    rng = np.random.default_rng(seed)
    model = LinearModel(np.array([400.0, 900.0]))
    x, steps = np.broadcast_to(truth, (runs, len(truth))).copy(), []
    for k, dt in enumerate((0.5, 1.0, 2.0, 1.0)):
        x = transition.function(x, dt) + rng.multivariate_normal(np.zeros(len(truth)), transition.covar(dt), runs)
        s = np.array([[100.0 * k, 0.0], [3000.0, 2000.0 - 50.0 * k]]) + np.zeros((runs, 2, 2))
        z, _ = model.measure(x[:, :2], s, rng.normal(size=(runs, 2, 2)) * np.sqrt(model.var)[:, None])
        steps.append((dt, z, s, model))
    return steps


def run_estimator(name, mean0, cov0, steps, transition, runs):
    est = estimators.get_estimator(name)
    params = est.params()
    state = est.init(mean0, cov0, np.arange(runs), 5, params)
    out = []
    for dt, z, s, model in steps:
        state, _ = est.update(est.predict(state, transition, dt, params), z, s, model, params)
        out.append(est.moments(state))
    return out


CASES: dict[str, tuple[TransitionModel, np.ndarray, np.ndarray]] = {  # transition, prior mean, prior covariance
    "random_walk": (RandomWalk(30.0), np.array([1000.0, 2000.0]), np.array([[2.5e5, 5e4], [5e4, 1.6e5]])),
    "constant_velocity": (
        ConstantVelocity(2.0),
        np.array([1000.0, 2000.0, 10.0, -5.0]),
        np.diag([2.5e5, 1.6e5, 100.0, 64.0]),
    ),
}


# Every estimator takes a state larger than the position: the Gaussian-sum filter splits along the
# position only, the rest of the state moving with it (estimators.mixture.joint_split).
@pytest.mark.parametrize(("name", "case"), [(n, c) for n in estimators.ESTIMATORS for c in CASES])
def test_estimator_equals_the_kalman_filter_on_a_linear_gaussian_model(name, case):
    transition, mean0, cov0 = CASES[case]
    runs = 2
    steps = linear_steps(transition, mean0, runs, seed=3)
    want = kalman_filter(np.broadcast_to(mean0, (runs, len(mean0))), cov0, steps, transition)
    got = run_estimator(name, mean0, cov0, steps, transition, runs)
    state0 = estimators.get_estimator(name).init(mean0, cov0, np.arange(1), 0, estimators.default_params(name))
    for (m, c), (mk, ck) in zip(got, want):
        std = np.sqrt(np.diagonal(ck, axis1=-2, axis2=-1))
        if isinstance(state0, estimators.GaussianState):
            np.testing.assert_allclose(m, mk, rtol=1e-10, atol=1e-10 * np.abs(mk).max())
            np.testing.assert_allclose(c, ck, rtol=1e-10, atol=1e-10 * np.abs(ck).max())
        else:
            assert name in ESTIMATOR_TOLERANCES, f"{name}: state {type(state0).__name__}, give its tolerance"
            tol_mean, tol_std = ESTIMATOR_TOLERANCES[name]
            assert np.all(np.abs(m - mk) <= tol_mean * std), (name, np.abs(m - mk) / std)
            np.testing.assert_allclose(np.sqrt(np.diagonal(c, axis1=-2, axis2=-1)), std, rtol=tol_std)


# ------------------------------------------------------------------ a moving emitter, end to end


def moving_emitter_tdoa(runs, steps, transition, mean0, cov0, seed):
    """Truths drawn from the prior and moved by the transition; TDOA of three fixed UAVs at 1 s."""
    rng = np.random.default_rng(seed)
    model = TdoaModel(np.array([1000.0, 800.0, 1200.0]), 1e-8)
    s = np.broadcast_to(np.array([[0.0, 0.0], [10000.0, 0.0], [5000.0, 10000.0]]), (runs, 3, 2))
    x = rng.multivariate_normal(mean0, cov0, runs)
    out = []
    for _ in range(steps):
        x = transition.function(x, 1.0) + rng.multivariate_normal(np.zeros(4), transition.covar(1.0), runs)
        z, _ = model.measure(x[:, :2], s, model.sigma_toa * rng.standard_normal((runs, 3)))
        out.append((1.0, z, s, model, x))
    return out


@pytest.mark.parametrize("name", sorted(estimators.ESTIMATORS))
def test_constant_velocity_emitter_is_tracked_consistently(name):
    """4-D state [x, y, vx, vy] through every estimator that takes one, 200 seeded runs of 30 s: the
    average NEES of the final state is within its 99 % chi-square band (4 dof), and the velocity
    is learnt (its error well below the prior's 10 m/s)."""
    transition = ConstantVelocity(0.5)
    mean0, cov0 = np.array([5000.0, 4000.0, 8.0, -5.0]), np.diag([300.0**2, 300.0**2, 10.0**2, 10.0**2])
    runs = 200
    data = moving_emitter_tdoa(runs, 30, transition, mean0, cov0, seed=11)
    got = run_estimator(name, mean0, cov0, [d[:4] for d in data], transition, runs)
    mean, cov = got[-1]
    err = mean - data[-1][4]
    nees = np.einsum("mi,mij,mj->m", err, np.linalg.inv(cov), err)
    band = stats.chi2.ppf([0.005, 0.995], 4 * runs) / runs
    assert band[0] <= nees.mean() <= band[1], (name, nees.mean(), band)
    assert np.sqrt(np.mean(np.sum(err[:, 2:] ** 2, axis=-1))) < 2.0
