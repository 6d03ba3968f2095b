"""Transition models: how the estimator's state moves over a time interval dt, and the state's layout.

A transition model is an object that takes the time interval (as Stone Soup's
`RandomWalk.covar(time_interval)` or FilterPy's `Q_discrete_white_noise(dim, dt, var)`):
x_{k+1} = f(x_k, dt) + w, w ~ N(0, Q(dt)), with the Jacobian F(dt) of f (the matrix of a linear
model). Every estimator's `predict(state, transition, dt, params)` takes one. foxhunt's emitter
is static: its transition is `RandomWalk`, whose diffusion d [m^2/s] (the scenario's
`[estimator] process_noise`) gives Q(dt) = d dt I; at the usual dt = 1 s that is d I per step.

State layout: a state vector (..., n) holds the emitter's horizontal position in its first two
components (`POSITION_MAPPING`); anything else (a velocity, for a moving emitter) follows.
Measurement models see the position only: `on_state(model, n)` is the model over an n-D state
(its Jacobian padded with zeros for the other components), and `position`/`position_cov` take
the position part of a mean (..., n) and a covariance (..., n, n).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

import numpy as np

from foxhunt.linalg import symmetrize
from foxhunt.models.base import Linearization, MeasurementModel

POSITION_MAPPING = (0, 1)  # the state components that are the emitter's horizontal position x, y [m]


def position(mean: np.ndarray) -> np.ndarray:
    """The position part (..., 2) [m] of states (..., n); the states themselves when n = 2."""
    return mean if mean.shape[-1] == 2 else mean[..., :2]


def position_cov(cov: np.ndarray) -> np.ndarray:
    """The position block (..., 2, 2) [m^2] of covariances (..., n, n); cov itself when n = 2."""
    return cov if cov.shape[-1] == 2 else cov[..., :2, :2]


@runtime_checkable
class TransitionModel(Protocol):
    """x_{k+1} = function(x_k, dt) + w, w ~ N(0, covar(dt)); dt [s] the interval between the two states."""

    @property
    def ndim(self) -> int:
        """n, the size of the state vector (position first, `POSITION_MAPPING`)."""
        ...

    @property
    def static(self) -> bool:
        """function is the identity (the emitter does not move): a prediction only adds covar(dt)."""
        ...

    def function(self, state_mean: np.ndarray, dt: float) -> np.ndarray:
        """f(x, dt) for states (..., n) -> (..., n)."""
        ...

    def matrix(self, dt: float) -> np.ndarray:
        """F(dt) = df/dx (n, n), the matrix of a linear model."""
        ...

    def covar(self, dt: float) -> np.ndarray:
        """Q(dt) (n, n), the covariance of the state's change over dt."""
        ...


@dataclass(frozen=True)
class RandomWalk:
    """A state that diffuses: f(x, dt) = x, Q(dt) = diffusion dt I for a scalar diffusion [m^2/s] >= 0
    (per component), D dt for a matrix D (n, n) [m^2/s] (symmetric positive semi-definite).

    The emitter's model (a static emitter whose estimate is kept from over-confidence by a small
    diffusion): the scenario's `[estimator] process_noise` is its scalar diffusion.
    """

    diffusion: float | np.ndarray = 0.0  # [m^2/s]
    ndim: int = 2

    @property
    def static(self) -> bool:
        return True

    def function(self, state_mean: np.ndarray, dt: float) -> np.ndarray:
        return state_mean

    def matrix(self, dt: float) -> np.ndarray:
        return np.eye(self.ndim)

    def covar(self, dt: float) -> np.ndarray:
        if np.ndim(self.diffusion):
            return np.asarray(self.diffusion, dtype=float) * dt
        # (diffusion dt) first: at dt = 1 s exactly the per-step q I of a scalar q = diffusion
        return (self.diffusion * dt) * np.eye(self.ndim)


@dataclass(frozen=True)
class ConstantVelocity:
    """A moving emitter: state [x, y, vx, vy] [m, m, m/s, m/s], f(x, dt) = F(dt) x with
    F = [I, dt I; 0, I] (the position moves by v dt), and the discrete white-noise acceleration
    model: an acceleration of std acceleration_std [m/s^2] per axis drawn per interval and held
    over it, Q(dt) = sigma_a^2 G G^T with G = [dt^2/2 I; dt I], i.e.

        Q = sigma_a^2 [dt^4/4 I, dt^3/2 I; dt^3/2 I, dt^2 I];

    plus `diffusion` [m^2/s] on the position (the scenario's `[estimator] process_noise`, as
    RandomWalk's: diffusion dt I in the position block).
    """

    acceleration_std: float = 0.0  # [m/s^2]
    diffusion: float = 0.0  # [m^2/s]
    ndim: int = 4

    @property
    def static(self) -> bool:
        return False

    def matrix(self, dt: float) -> np.ndarray:
        f = np.eye(4)
        f[0, 2] = f[1, 3] = dt
        return f

    def function(self, state_mean: np.ndarray, dt: float) -> np.ndarray:
        out = np.array(state_mean, dtype=float, copy=True)
        out[..., :2] += dt * out[..., 2:4]
        return out

    def covar(self, dt: float) -> np.ndarray:
        g = np.vstack([0.5 * dt * dt * np.eye(2), dt * np.eye(2)])
        q = self.acceleration_std**2 * (g @ g.T)
        q[:2, :2] += (self.diffusion * dt) * np.eye(2)
        return q


def velocity(mean: np.ndarray) -> np.ndarray:
    """The velocity part (..., 2) [m/s] of constant-velocity states (..., 4)."""
    return mean[..., 2:4]


def predict_gaussian(
    mean: np.ndarray, cov: np.ndarray, transition: TransitionModel, dt: float
) -> tuple[np.ndarray, np.ndarray]:
    """The Kalman prediction of N(mean (..., n), cov (..., n, n)) over dt [s]: f(mean), F P F^T + Q.

    A static transition adds Q only (P + Q, symmetrized; cov itself when Q = 0), so a random walk
    reproduces P + q I to the bit."""
    q = transition.covar(dt)
    if transition.static:
        return mean, (cov if not q.any() else symmetrize(cov + q))
    f = transition.matrix(dt)
    return transition.function(mean, dt), symmetrize(f @ cov @ f.T + q)


def on_state(model: Any, ndim: int) -> Any:
    """`model` over states of ndim components (position first): model itself for ndim = 2."""
    if ndim == 2 or getattr(model, "ndim", None) == ndim:  # a model over the state itself (models.gnss_bias)
        return model
    if isinstance(model, StateMeasurement):
        model = model.base
    return StateMeasurement(model, ndim)


@dataclass(frozen=True)
class StateMeasurement:
    """A measurement model of the position evaluated on n-D states (..., n): h(x) = h_base(x[:2]), its
    Jacobian [H_base, 0] (..., m, n). Every other attribute is the base model's."""

    base: MeasurementModel
    ndim: int

    def __getattr__(self, name: str) -> Any:  # the base's fields (altitudes, c, sigma_toa, ...)
        if name == "base":  # not yet set (e.g. while unpickling): no recursion
            raise AttributeError(name)
        return getattr(self.base, name)

    def position_model(self) -> MeasurementModel:
        """The model of the position alone (base): h depends on nothing else."""
        return self.base

    def _pad(self, jac: np.ndarray) -> np.ndarray:
        return np.concatenate([jac, np.zeros(jac.shape[:-1] + (self.ndim - jac.shape[-1],))], axis=-1)

    @property
    def n_sensors(self) -> int:
        return self.base.n_sensors

    @property
    def dim(self) -> int:
        return self.base.dim

    @property
    def constant_noise(self) -> bool:
        return self.base.constant_noise

    def predict(self, p: np.ndarray, s: np.ndarray) -> np.ndarray:
        return self.base.predict(position(p), s)

    def jacobian(self, p: np.ndarray, s: np.ndarray) -> np.ndarray:
        return self._pad(self.base.jacobian(position(p), s))

    def linearize(self, p: np.ndarray, s: np.ndarray) -> Linearization:
        """The base's linearization at the position, H padded; aux the base's Linearization."""
        lin = self.base.linearize(position(p), s)
        return Linearization(lin.h, self._pad(lin.jac), lin.noise, lin)

    def noise_cov(self, p: np.ndarray, s: np.ndarray) -> np.ndarray:
        return self.base.noise_cov(None if p is None else position(p), s)

    def error_std(self, p: np.ndarray, s: np.ndarray) -> np.ndarray | float:
        return self.base.error_std(None if p is None else position(p), s)

    def measure(self, p: np.ndarray, s: np.ndarray, errors: np.ndarray) -> tuple[np.ndarray, Linearization]:
        z, lin = self.base.measure(position(p), s, errors)
        return z, Linearization(lin.h, self._pad(lin.jac), lin.noise, lin)

    def residual(self, z: np.ndarray, h: np.ndarray) -> np.ndarray:
        return self.base.residual(z, h)

    def measurement_mean(self, h: np.ndarray, weights: np.ndarray) -> np.ndarray:
        return self.base.measurement_mean(h, weights)

    def impossible(self, z: np.ndarray, s: np.ndarray) -> np.ndarray:
        return self.base.impossible(z, s)

    def position_vjp(self, lin: Linearization, g_jac: np.ndarray, g_noise: np.ndarray | None = None) -> np.ndarray:
        """The base's dF/ds: only the position columns of H move with the sensors."""
        return self.base.position_vjp(lin.aux, g_jac[..., :2], g_noise)

    def sensors(self, idx: np.ndarray) -> StateMeasurement:
        return StateMeasurement(self.base.sensors(idx), self.ndim)

    def runs(self, idx: np.ndarray) -> StateMeasurement:
        return StateMeasurement(self.base.runs(idx), self.ndim)
