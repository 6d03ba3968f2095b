"""The measurement-model interface that estimators, criteria and planners use.

A measurement model says what the sensors (the UAVs) measure of a 2-D emitter
position p: the prediction h(p; s), its Jacobian H = dh/dp, the noise covariance R,
the residual z - h and the mean of several predictions, and how the Jacobian and R move with the sensor positions s (dH/ds
and dR/ds, as a vector-Jacobian product, for the planners' gradients). It is built once from
the fixed part of the geometry (sensor altitudes, the emitter's altitude, the noise)
and evaluated at the sensor positions s of each step or candidate.

Shapes: leading axes broadcast (runs first; planners add candidate axes): emitter
positions p (..., 2) [m], sensor positions s (..., N, 2) [m]; m measurements per
sensor set, e.g. m = N - 1 range differences.

A new kind of measurement (sensor position errors, clock offsets, range-dependent
noise, FDOA, AOA) is a new class with these methods; nothing else changes.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple, Protocol, TypeVar, runtime_checkable

import numpy as np


class Linearization(NamedTuple):
    """h, H and R at (p, s), and what the model needs to differentiate them with respect to s."""

    h: np.ndarray  # (..., m) predicted measurement
    jac: np.ndarray  # (..., m, 2) H = dh/dp
    noise: np.ndarray  # (m, m) or (..., m, m) R at (p, s)
    aux: Any  # model-specific intermediates for `position_vjp` (e.g. unit vectors and ranges)


@runtime_checkable
class MeasurementModel(Protocol):
    """What estimators, criteria and planners need of a measurement (see the module doc)."""

    @property
    def n_sensors(self) -> int:
        """N, the number of sensors the model is built for."""
        ...

    @property
    def dim(self) -> int:
        """m, the size of one measurement vector."""
        ...

    @property
    def constant_noise(self) -> bool:
        """R does not depend on (p, s): callers may evaluate it once, and dF/dR is not needed."""
        ...

    def predict(self, p: np.ndarray, s: np.ndarray) -> np.ndarray:
        """h(p; s) (..., m)."""
        ...

    def jacobian(self, p: np.ndarray, s: np.ndarray) -> np.ndarray:
        """H = dh/dp at (p, s) (..., m, 2)."""
        ...

    def linearize(self, p: np.ndarray, s: np.ndarray) -> Linearization:
        """h, H and R in one pass, with what `position_vjp` needs."""
        ...

    def noise_cov(self, p: np.ndarray, s: np.ndarray) -> np.ndarray:
        """R at (p, s): (m, m), or (..., m, m) when it depends on the geometry (e.g. on the ranges)."""
        ...

    def error_std(self, p: np.ndarray, s: np.ndarray) -> np.ndarray | float:
        """Standard deviation of each sensor's raw error at (p, s), (..., N) or a scalar, in the
        units `measure` takes (for TDOA: each UAV's TOA error [s])."""
        ...

    def measure(self, p: np.ndarray, s: np.ndarray, errors: np.ndarray) -> tuple[np.ndarray, Linearization]:
        """The measurement z (..., m) of an emitter truly at p, taken at s with the sensors' raw
        errors (..., N) (the simulation draws them: error_std x standard normals, plus outliers),
        and the linearization at the truth (for the bound)."""
        ...

    def residual(self, z: np.ndarray, h: np.ndarray) -> np.ndarray:
        """z - h in the measurement's own space (e.g. wrapped for angles); (..., m). FilterPy's
        `residual_z`: residual(h, h) = 0."""
        ...

    def measurement_mean(self, h: np.ndarray, weights: np.ndarray) -> np.ndarray:
        """The weighted mean of measurements h (..., P, m) with weights (P,) summing to 1, in the
        measurement's own space (e.g. a circular mean for angles): what statistical linearization
        (the unscented transform) takes as the predicted measurement; FilterPy's `z_mean_fn`. -> (..., m)."""
        ...

    def impossible(self, z: np.ndarray, s: np.ndarray) -> np.ndarray:
        """(...,) bool: the measurement vectors z (..., m) taken at s (..., N, 2) that no emitter
        position can explain even with the noise (for TDOA: a range difference beyond the 3-D
        distance of its two sensors plus 5 sigma). Estimators never see them: the caller rejects
        them before any update, as a fault of the data, not of the estimate."""
        ...

    def position_vjp(self, lin: Linearization, g_jac: np.ndarray, g_noise: np.ndarray | None = None) -> np.ndarray:
        """dF/ds (..., N, 2) from dF/dH = g_jac (..., m, 2) and dF/dR = g_noise (..., m, m), for H and
        R at `lin`'s (p, s); g_noise is None for a model with constant_noise."""
        ...

    def sensors(self, idx: np.ndarray) -> MeasurementModel:
        """The model of the sensors idx only (those that heard an emission), in that order."""
        ...

    def runs(self, idx: np.ndarray) -> MeasurementModel:
        """The model of runs idx, where a per-run field has a run axis; shared fields pass through."""
        ...

    # What differs between models on the way from the sensors' reports to an update (models.report),
    # in the information bound and in the fast paths: asked of the model, never read off its class.

    @property
    def plain(self) -> bool:
        """The model is SPEC section 1's plain one (constant R, no error model, no calibration): what the
        compiled loop (sim.fastloop) and the plain information step J + H^T R^-1 H implement. A model
        that changes h, R or the measurement says False."""
        ...

    @property
    def calibrated(self) -> bool:
        """Its measurement is calibrated against a reference emitter's (`calibrate`): a report needs the
        reference's readings too."""
        ...

    def from_readings(self, readings: np.ndarray) -> np.ndarray:
        """The measurement z (..., m) of the sensors' raw readings (..., N) (for TDOA: TOAs [s], any
        common epoch -> range differences against the first sensor [m])."""
        ...

    def calibrate(self, z: np.ndarray, z_ref: np.ndarray, s: np.ndarray) -> np.ndarray:
        """z (..., m) calibrated against the reference's measurement z_ref (..., m), both taken at s
        (..., N, 2); only for a `calibrated` model (others raise TypeError)."""
        ...

    def at_altitudes(self, altitudes: np.ndarray) -> MeasurementModel:
        """The model with its sensors at the (reported) altitudes (N,) or (..., N) [m]; a model that
        has no altitudes returns itself."""
        ...

    def with_position_var(self, position_var: np.ndarray | float) -> MeasurementModel:
        """The model with the sensors' reported horizontal positions uncertain, per-axis variance
        position_var (N,) or (..., N) [m^2], projected into R (a model without them: raises TypeError)."""
        ...

    def position_variance(self) -> np.ndarray | None:
        """The sensors' position variances (N,) or (..., N) [m^2] projected into R, or None (exact positions)."""
        ...

    def noise_jacobian(self, lin: Linearization) -> np.ndarray | None:
        """dR/dp (..., 2, m, m) [m] at lin's (p, s) (the spread term of the Fisher information), None
        where R does not depend on p."""
        ...

    def height_noise_jacobian(self, lin: Linearization) -> np.ndarray | None:
        """dR/dz_e (..., m, m) [m] at lin's (p, s), the emitter height's part of dR (the height bank's
        bound), None where R does not depend on the emitter's height."""
        ...


MEASUREMENT_MODELS: dict[str, type] = {}  # every measurement-model class by name (register_model)
_M = TypeVar("_M", bound=type)


def register_model(name: str) -> Callable[[_M], _M]:
    """Register a measurement-model class under `name` (a class decorator). The registry is what
    the models' contract (tests/test_contract.py) runs over: a registered model passes it."""

    def deco(cls: _M) -> _M:
        MEASUREMENT_MODELS[name] = cls
        return cls

    return deco
