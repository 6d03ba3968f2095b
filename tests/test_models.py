"""The measurement-model seam: a new kind of measurement is a new class, nothing else changes.

`RangeNoiseTdoa` below (written here, not in foxhunt) is TDOA with range-dependent noise: UAV
i's TOA variance is sigma_0^2 (r_i / r_0)^gamma (Dogancay's model), so
R_jk = c^2 (s_1^2 + delta_jk s_{j}^2). Given only its methods, the criteria's analytic
gradient (with the dR/ds term) matches finite differences, the EKF uses the local R, the
planners and the closed loop run with it, and with gamma = 0 it is `TdoaModel` to the bit.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest

from foxhunt import estimators
from foxhunt.models import Linearization, MeasurementModel, TdoaModel
from foxhunt.models import tdoa as tdoa_fns
from foxhunt.planning import criteria, planners
from foxhunt.scenario import load_scenario
from foxhunt.scenario_to_problem import problem_from_scenario
from foxhunt.sim import Problem, simulate
from foxhunt.sim.problem import World

C = tdoa_fns.SPEED_OF_LIGHT


@dataclass(frozen=True)
class RangeNoiseTdoa:
    base: TdoaModel
    r0: float = 5000.0  # m, where the TOA noise is base.sigma_toa
    gamma: float = 2.0

    @property
    def n_sensors(self):
        return self.base.n_sensors

    @property
    def dim(self):
        return self.base.dim

    @property
    def constant_noise(self):
        return self.gamma == 0.0

    def predict(self, p, s):
        return self.base.predict(p, s)

    def jacobian(self, p, s):
        return self.base.jacobian(p, s)

    def residual(self, z, h):
        return z - h

    def measurement_mean(self, h, weights):
        return self.base.measurement_mean(h, weights)

    def impossible(self, z, s):
        """TdoaModel's test with sigma_0: the range differences no emitter explains do not depend on
        where the noise is larger."""
        return self.base.impossible(z, s)

    def error_std(self, p, s):
        """sigma_i [s] (..., N): the TOA noise grows with the slant range."""
        return self.base.sigma_toa * (self.base.linearize(p, s).aux[1] / self.r0) ** (0.5 * self.gamma)

    def measure(self, p, s, errors):
        z, lin = self.base.measure(p, s, errors)
        return z, Linearization(lin.h, lin.jac, self._r(self._var(lin.aux[1])), lin.aux)

    def _var(self, rng):
        """c^2 sigma_i^2 (..., N) [m^2] at slant ranges rng (..., N)."""
        return (C * self.base.sigma_toa) ** 2 * (rng / self.r0) ** self.gamma

    def _r(self, var):
        m = var.shape[-1] - 1
        return var[..., :1, None] * np.ones((m, m)) + var[..., 1:, None] * np.eye(m)

    def linearize(self, p, s):
        lin = self.base.linearize(p, s)
        return Linearization(lin.h, lin.jac, self._r(self._var(lin.aux[1])), lin.aux)

    def noise_cov(self, p, s):
        return self.linearize(p, s).noise

    def position_vjp(self, lin, g_jac, g_noise=None):
        out = self.base.position_vjp(lin, g_jac)
        if g_noise is None:
            return out
        u, rng = lin.aux
        # dF/dvar_1 = sum of every g_jk; dF/dvar_j = g_jj. dvar_i/dr_i = gamma var_i / r_i, dr_i/ds^i = -u_i.
        g_var = np.concatenate(
            [np.sum(g_noise, axis=(-2, -1))[..., None], np.diagonal(g_noise, axis1=-2, axis2=-1)], axis=-1
        )
        dvar = self.gamma * self._var(rng) / rng
        return out - (g_var * dvar)[..., None] * u

    def sensors(self, idx):
        return RangeNoiseTdoa(self.base.sensors(idx), self.r0, self.gamma)

    # the report path's members (models.base): TDOA's readings, no calibration, no position errors
    plain = False
    calibrated = False

    def from_readings(self, readings):
        return self.base.from_readings(readings)

    def calibrate(self, z, z_ref, s):
        return self.base.calibrate(z, z_ref, s)

    def at_altitudes(self, altitudes):
        return RangeNoiseTdoa(self.base.at_altitudes(altitudes), self.r0, self.gamma)

    def with_position_var(self, position_var):
        raise TypeError("RangeNoiseTdoa has no position errors")

    def position_variance(self):
        return None

    def noise_jacobian(self, lin):
        """dR/dp (..., 2, m, m): dvar_i/dp = (gamma var_i / r_i) u_i."""
        u, rng = lin.aux
        dvar = self.gamma * self._var(rng) / rng
        return np.stack([self._r(dvar * u[..., 0]), self._r(dvar * u[..., 1])], axis=-3)

    def height_noise_jacobian(self, lin):
        raise TypeError("RangeNoiseTdoa: the emitter's height is not a parameter here")

    def runs(self, idx):
        return RangeNoiseTdoa(self.base.runs(idx), self.r0, self.gamma)


def scene(seed=3, m=5, n=3):
    rng = np.random.default_rng(seed)
    a = rng.normal(size=(m, 2, 2))
    p_prior = a @ np.swapaxes(a, -1, -2) * 2e5 + 5e4 * np.eye(2)
    p_hat = rng.uniform(4000.0, 8000.0, (m, 2))
    s = rng.uniform(-3000.0, 3000.0, (m, n, 2))
    model = RangeNoiseTdoa(TdoaModel(np.linspace(600.0, 1500.0, n), 3e-8, 40.0))
    return p_prior, p_hat, s, model


def test_the_toy_model_is_a_measurement_model():
    assert isinstance(scene()[3], MeasurementModel)


@pytest.mark.parametrize("name", ["D", "A", "E"])
@pytest.mark.parametrize("n", [2, 3])
def test_criterion_gradient_with_range_dependent_noise_matches_finite_differences(name, n):
    p_prior, p_hat, s, model = scene(n=n)
    value, grad = criteria.criterion_gradient(name, p_prior, p_hat, s, model)
    np.testing.assert_allclose(value, criteria.criterion_value(name, p_prior, p_hat, s, model), rtol=1e-13)
    step, fd = 0.05, np.empty_like(s)
    for i in range(n):
        for k in range(2):
            d = np.zeros_like(s)
            d[:, i, k] = step
            fd[:, i, k] = (
                criteria.criterion_value(name, p_prior, p_hat, s + d, model)
                - criteria.criterion_value(name, p_prior, p_hat, s - d, model)
            ) / (2 * step)
    scale = np.max(np.abs(grad), axis=(-2, -1), keepdims=True)
    assert np.max(np.abs(grad - fd) / scale) < 1e-6
    # and the noise term matters: without dR/ds the gradient is off by far more than that
    without = criteria.position_gradient(
        model.base,
        model.linearize(p_hat, s),
        criteria.sandwich2(
            criteria.predicted_posterior(p_prior, p_hat, s, model),
            criteria.get_criterion(name)(criteria.predicted_posterior(p_prior, p_hat, s, model))[1],
        ),
    )
    assert np.max(np.abs(without - fd) / scale) > 1e-3


def test_ekf_takes_the_local_noise():
    p_prior, p_hat, s, model = scene(n=3)
    z = model.predict(p_hat, s) + 3.0
    upd = estimators.ekf_update(p_hat, p_prior, z, s, model)
    h, r = model.jacobian(p_hat, s), model.noise_cov(p_hat, s)
    s_cov = h @ p_prior @ np.swapaxes(h, -1, -2) + r
    gain = p_prior @ np.swapaxes(h, -1, -2) @ np.linalg.inv(s_cov)
    np.testing.assert_allclose(upd.mean, p_hat + (gain @ (z - model.predict(p_hat, s))[..., None])[..., 0], rtol=1e-12)
    np.testing.assert_allclose(upd.innovation_cov, s_cov, rtol=1e-12)
    np.testing.assert_allclose(upd.cov, (np.eye(2) - gain @ h) @ p_prior, rtol=1e-7, atol=1e-9)


def test_with_gamma_zero_it_is_the_tdoa_model_to_the_bit_in_the_closed_loop():
    pr = problem_from_scenario(load_scenario("default").with_overrides(duration=40.0))
    w = pr.world
    flat = RangeNoiseTdoa(w.model, gamma=0.0)
    ref = simulate(pr, "gradient", "A", [0, 1]).kept_trajectories()
    swapped = Problem(World(**{**vars(w), "model": flat}), pr.estimation, pr.seed, pr.planner_options)
    got = simulate(swapped, "gradient", "A", [0, 1]).kept_trajectories()
    np.testing.assert_array_equal(got.est, ref.est)
    np.testing.assert_array_equal(got.cov, ref.cov)
    np.testing.assert_array_equal(got.positions, ref.positions)


@pytest.mark.parametrize("planner", ["gradient", "search", "horizon"])
def test_planners_run_with_range_dependent_noise_and_it_changes_their_paths(planner):
    pr = problem_from_scenario(load_scenario("default").with_overrides(duration=30.0))
    w = pr.world
    ranged = Problem(World(**{**vars(w), "model": RangeNoiseTdoa(w.model)}), pr.estimation, pr.seed, pr.planner_options)
    ref = simulate(pr, planner, "D", [0]).kept_trajectories()
    got = simulate(ranged, planner, "D", [0]).kept_trajectories()
    assert np.all(np.isfinite(got.est)) and np.all(np.isfinite(got.criterion[:, 1:]))
    assert np.max(np.abs(got.positions - ref.positions)) > 1.0  # the planner sees the noise model
    assert planners.get_planner(planner).uses_criterion
