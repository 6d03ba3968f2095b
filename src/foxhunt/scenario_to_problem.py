"""A scenario (the file's schema, foxhunt.scenario) resolved into a `Problem` (foxhunt.sim.problem):
the world, the measurement models of the truth and of the filter, the UAVs' position errors, the
receivers' clocks, the reference emitter, the estimation set-up and the planner's options. SI units
and radians throughout.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from foxhunt.estimators.height import HeightPrior
from foxhunt.models.base import MeasurementModel
from foxhunt.models.noisy_tdoa import NoisyTdoaModel, as_calibrated
from foxhunt.models.tdoa import TdoaModel
from foxhunt.models.transition import ConstantVelocity, RandomWalk
from foxhunt.planning import motion
from foxhunt.scenario import Scenario, ScenarioError
from foxhunt.sim.problem import Estimation, Problem, ReferenceEmitter, World
from foxhunt.sim.sensor_errors import ClockErrors, PositionErrors


def problem_from_scenario(sc: Scenario, *, truth: bool = True) -> Problem:
    """The Problem of scenario `sc`: its world, estimation set-up, seed and planner options.

    truth=False leaves the emitter's true position out (World.truth None): the problem of the live
    engine (`plan`, `fly`, `locate`), which never knows it; only a simulation needs it."""
    cons = sc.constraints
    moving = sc.emitter.motion == "constant_velocity"
    if moving and not truth:
        raise ScenarioError(
            'emitter.motion: "constant_velocity" is for the simulations (run, montecarlo, sweep) so far; '
            "locate, plan and fly take a static emitter"
        )
    altitude = np.array([u.altitude for u in sc.uav], dtype=float)
    truth_model, filter_model, position_errors = measurement_models(sc, altitude)
    world = World(
        steps=sc.steps,
        dt=sc.dt,
        truth=np.array(sc.emitter.position, dtype=float) if truth else None,
        positions0=np.array([u.position for u in sc.uav], dtype=float),
        headings0=np.deg2rad([u.heading for u in sc.uav]),
        fleet=motion.Fleet(
            speed=np.array([u.speed for u in sc.uav], dtype=float),
            max_turn_rate=np.deg2rad([u.max_turn_rate for u in sc.uav]),
            altitude=altitude,
            dt=sc.dt,
        ),
        constraints=motion.Constraints(
            standoff=cons.standoff,
            min_separation=cons.min_separation,
            max_separation=cons.max_separation,
            no_fly_centers=np.array([z.center for z in cons.no_fly], dtype=float).reshape(-1, 2),
            no_fly_radii=np.array([z.radius for z in cons.no_fly], dtype=float),
            area=None if cons.area is None else np.array(cons.area, dtype=float),
        ),
        model=truth_model,
        outlier_fraction=sc.measurement.outlier_fraction,
        outlier_delay=sc.measurement.outlier_delay,
        position_errors=position_errors,
        clock_errors=ClockErrors(sc.measurement.clock_offset_std, sc.measurement.clock_drift_std)
        if sc.measurement.clock_offsets
        else None,
        reference=reference_emitter(sc, truth_model),
        truth_velocity=np.array(sc.emitter.velocity or [0.0, 0.0], dtype=float) if moving and truth else None,
        truth_acceleration_std=sc.emitter.acceleration_std if moving else 0.0,
    )
    mean, cov = np.array(sc.prior.mean, dtype=float), sc.prior.matrix()
    if moving:  # the state [x, y, vx, vy]: the velocity's prior beside the position's, independent of it
        mean = np.concatenate([mean, np.array(sc.prior.velocity or [0.0, 0.0], dtype=float)])
        cov = np.block([[cov, np.zeros((2, 2))], [np.zeros((2, 2)), sc.prior.velocity_std**2 * np.eye(2)]])
    estimation = Estimation(
        prior_mean=mean,
        prior_cov=cov,
        method=sc.estimator.method,
        params=sc.estimator.params(),
        transition=ConstantVelocity(sc.emitter.acceleration_std, sc.estimator.process_noise)
        if moving
        else RandomWalk(sc.estimator.process_noise),
        gate=sc.estimator.gate,
        gate_patience=sc.estimator.gate_patience,
        model=filter_model,
        height=HeightPrior(
            sc.prior.altitude if sc.prior.altitude is not None else sc.emitter.altitude,
            sc.prior.altitude_std,
            sc.estimator.height_nodes,
        )
        if sc.prior.altitude_std > 0.0
        else None,
        bias=position_errors
        if position_errors is not None and position_errors.has_bias and sc.estimator.model_position_errors
        else None,
    )
    return Problem(world, estimation, sc.seed, sc.planner.options())


def measurement_models(
    sc: Scenario, altitude: np.ndarray
) -> tuple[TdoaModel, MeasurementModel | None, PositionErrors | None]:
    """The truth's measurement model, the filter's (None: the same) and the UAVs' GNSS errors (None:
    exact), from [measurement]'s reference_range / path_loss_exponent, [[uav]]'s position_* and
    [estimator]'s model_range_noise / model_position_errors. Without those keys: TdoaModel, None, None."""
    ms, est = sc.measurement, sc.estimator
    base = TdoaModel(altitude, ms.sigma_toa, sc.emitter.altitude, sc.propagation_speed)
    truth = base
    if ms.path_loss_exponent is not None:
        truth = NoisyTdoaModel(
            altitude,
            ms.sigma_toa,
            sc.emitter.altitude,
            sc.propagation_speed,
            ms.reference_range_m,
            ms.path_loss_exponent,
        )
    std = np.array([u.position_std for u in sc.uav], dtype=float)
    bias = np.array([u.position_bias_std for u in sc.uav], dtype=float)
    tau = np.array([np.inf if u.position_bias_tau is None else u.position_bias_tau for u in sc.uav], dtype=float)
    errors = PositionErrors(std, bias, tau) if np.any(std > 0) or np.any(bias > 0) else None
    ranged = ms.range_dependent and est.model_range_noise
    placed = errors is not None and est.model_position_errors
    if not ranged and not placed:
        told = base
    else:
        n = ms.path_loss_exponent if ranged else None
        told = NoisyTdoaModel(
            altitude,
            ms.sigma_toa,
            sc.emitter.altitude,
            sc.propagation_speed,
            ms.reference_range_m,
            0.0 if n is None else n,
            errors.total_var() if placed and errors is not None else 0.0,
        )
    ref = sc.reference
    if ref is not None and est.model_clock_offsets:  # the filter takes z calibrated against the reference
        told = as_calibrated(
            told,
            np.array(ref.position, dtype=float),
            ref.altitude,
            ms.sigma_toa if ref.sigma_toa is None else ref.sigma_toa,
        )
    if sc.prior.altitude is not None and sc.prior.altitude != sc.emitter.altitude:
        # the filter's emitter height is the prior's (mean): known and wrong where altitude_std = 0
        told = replace(truth if told is base else told, emitter_altitude=sc.prior.altitude)
    return truth, (None if told is base and truth is base else told), errors


def reference_emitter(sc: Scenario, truth: TdoaModel) -> ReferenceEmitter | None:
    """The scenario's [reference], with the model of what the UAVs measure of it (the truth's, at its
    altitude and with its sigma_toa), or None."""
    ref = sc.reference
    if ref is None:
        return None
    sigma = sc.measurement.sigma_toa if ref.sigma_toa is None else ref.sigma_toa
    return ReferenceEmitter(
        np.array(ref.position, dtype=float), replace(truth, sigma_toa=sigma, emitter_altitude=ref.altitude)
    )
