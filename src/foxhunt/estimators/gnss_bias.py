"""An estimator that carries the UAVs' GNSS biases as states (models.gnss_bias).

`with_gnss_bias(est, bias_std, bias_tau, white_var)` is `est` over [x, b^1..b^N]: its prior is the
emitter's with b ~ N(0, sigma_b^2 I) beside it (models.gnss_bias.bias_prior, also on a restart),
its prediction the emitter's transition with the biases' Gauss-Markov decay
(GnssBiasTransition), and its update the measurement of [x, b] (GnssBiasMeasurement: R's white part
only, the bias in h). The Gaussian filters (ekf, iekf, ukf) are n-D as they are; the Gaussian-sum
filter's components each carry the bias's blocks (estimators.mixture). The particle filter does not
(BIAS_ESTIMATORS; the scenario refuses the combination). `moments` is the position's marginal,
what the planners, the gate's checks and the metrics see. `update` takes the fleet's model (the closed
loop) or `GnssBiasMeasurement.heard`'s of the UAVs that heard (a log's emission, a live message: `locate`,
`plan`, `fly`); R's white part is the scenario's position_std for every UAV either way. With `consider` the biases are Schmidt-Kalman
consider parameters instead (not updated; the study compares both, docs/realism.md).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np

from foxhunt.estimators.base import Estimator, position_marginal
from foxhunt.models.gnss_bias import GnssBiasMeasurement, GnssBiasTransition, bias_prior

if TYPE_CHECKING:
    from foxhunt.models.report import Measurement
    from foxhunt.sim.sensor_errors import PositionErrors

BIAS_ESTIMATORS = ("gsf", "ekf", "iekf", "ukf")  # the estimators whose state takes the bias components


def heard_model(meas: Measurement, bias: PositionErrors | None) -> Any:
    """The model an update takes for `meas` (models.report.measurement: the UAVs that heard): its
    model, or, with the bias states of the errors `bias`, GnssBiasMeasurement.heard of those UAVs
    (their biases in h; what `locate`, `plan` and `fly` pass, a log's or a live message's UAVs)."""
    return meas.model if bias is None else GnssBiasMeasurement.heard(meas.model, meas.sensors, len(bias.std))


def with_gnss_bias(
    est: Estimator, bias_std: np.ndarray, bias_tau: np.ndarray, white_var: np.ndarray, consider: bool = False
) -> Estimator:
    """`est` with the N UAVs' biases as states (module doc): bias_std, bias_tau (N,) [m], [s], white_var
    (N,) [m^2] the per-axis variance of the white part of the GNSS error (what stays in R)."""
    if est.name not in BIAS_ESTIMATORS:
        raise ValueError(
            f"estimator.method: {est.name!r} does not estimate a GNSS bias ([[uav]] position_bias_std); "
            f"choose from {', '.join(BIAS_ESTIMATORS)} or set [estimator] model_position_errors = false"
        )
    bias_std, bias_tau = np.asarray(bias_std, dtype=float), np.asarray(bias_tau, dtype=float)
    white_var = np.asarray(white_var, dtype=float)

    def init(prior_mean, prior_cov, run_indices, seed, params):
        return est.init(*bias_prior(prior_mean, prior_cov, bias_std), run_indices, seed, params)

    def predict(state, transition, dt, params):
        return est.predict(state, GnssBiasTransition(transition, bias_std, bias_tau), dt, params)

    def update(state, z, s, model, params):
        # the fleet's model (the closed loop), or GnssBiasMeasurement.heard's of the UAVs that heard (logs, live)
        ids = model.ids if isinstance(model, GnssBiasMeasurement) else None
        told = model.position_model() if isinstance(model, GnssBiasMeasurement) else model
        white = white_var if ids is None else white_var[ids]
        # a model of the whole state, as transition.on_state's (not a MeasurementModel of the position)
        augmented: Any = GnssBiasMeasurement(
            told.with_position_var(white), told, state.mean.shape[-1], consider, ids, len(bias_std)
        )
        return est.update(state, z, s, augmented, params)

    def reset(state, idx, prior_mean, prior_cov, params):
        return est.reset(state, idx, *bias_prior(prior_mean, prior_cov, bias_std), params)

    # moments: the position's marginal (what planners and metrics see)
    return position_marginal(est, 2 + 2 * len(bias_std), init=init, predict=predict, update=update, reset=reset)
