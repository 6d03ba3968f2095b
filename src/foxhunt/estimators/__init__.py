"""Estimators of the emitter position (SPEC section 2), registered by name.

`base` has the protocol, the registry and the state conventions; `kalman` the EKF (the
paper's, the default), the iterated EKF (`iekf`) and the unscented KF (`ukf`); `particle`
the regularized particle filter (`pf`); `gate` the chi-square gate with lock-out recovery.
Each estimator is a set of pure batched functions over a state whose `mean` (M, 2) [m] and
`cov` (M, 2, 2) [m^2] the planners use, with a parameter class holding its `[estimator]`
keys. The measurement enters through a `foxhunt.models.MeasurementModel`.
"""

from foxhunt.estimators.base import (
    DEFAULT_ESTIMATOR,
    ESTIMATORS,
    Estimator,
    EstimatorParams,
    NoParams,
    Update,
    default_params,
    get_estimator,
    put_runs,
    register_estimator,
    select,
    take_runs,
)
from foxhunt.estimators.gate import Gate, GatedUpdate, gate_threshold, gated_update, normalized_innovation_squared
from foxhunt.estimators.gaussian import GaussianState, ekf_predict
from foxhunt.estimators.kalman import (
    IekfParams,
    UkfParams,
    ekf_update,
    gauss_newton_update,
    iekf_update,
    merwe_weights,
    sigma_points,
    ukf_update,
)
from foxhunt.estimators.mixture import GsfParams, MixtureState
from foxhunt.estimators.particle import (
    ParticleState,
    PfParams,
    effective_sample_size,
    kernel_bandwidth,
    log_normalize,
    particle_moments,
    pf_stream,
    systematic_resample,
)

__all__ = [
    "DEFAULT_ESTIMATOR",
    "ESTIMATORS",
    "Estimator",
    "EstimatorParams",
    "Gate",
    "GatedUpdate",
    "GaussianState",
    "GsfParams",
    "IekfParams",
    "MixtureState",
    "NoParams",
    "ParticleState",
    "PfParams",
    "UkfParams",
    "Update",
    "default_params",
    "effective_sample_size",
    "ekf_predict",
    "ekf_update",
    "gate_threshold",
    "gated_update",
    "gauss_newton_update",
    "get_estimator",
    "iekf_update",
    "kernel_bandwidth",
    "log_normalize",
    "merwe_weights",
    "normalized_innovation_squared",
    "particle_moments",
    "pf_stream",
    "put_runs",
    "register_estimator",
    "select",
    "sigma_points",
    "systematic_resample",
    "take_runs",
    "ukf_update",
]
