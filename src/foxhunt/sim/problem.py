"""A problem as arrays: the world, the estimation set-up and the planner's options (a plain data
class: `foxhunt.scenario_to_problem` reads a scenario file's schema into one).

`World` is what is out there and what the UAVs can do: the true emitter, the fleet and where it
starts, the constraints, the measurement physics (`model`) and how the TOAs are corrupted.
`Estimation` is what the filter is told: the estimator and its parameters, the prior, Q and
the gate. `Problem` joins them with the planner options and the seed of the random streams.
SI units and radians throughout.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np

from foxhunt import random_streams
from foxhunt.estimators import DEFAULT_ESTIMATOR, Estimator, EstimatorParams, default_params, get_estimator
from foxhunt.estimators.base import position_marginal
from foxhunt.estimators.gnss_bias import with_gnss_bias
from foxhunt.estimators.height import HeightPrior, height_bank
from foxhunt.models.base import MeasurementModel
from foxhunt.models.tdoa import TdoaModel
from foxhunt.models.transition import RandomWalk, TransitionModel
from foxhunt.planning import motion
from foxhunt.planning.planners import PlannerOptions
from foxhunt.sim.sensor_errors import ClockErrors, PositionErrors


class ReferenceEmitter(NamedTuple):
    """A reference emitter at a known position whose TOAs every UAV takes too (clock-offset calibration)."""

    position: np.ndarray  # p_ref (2,) [m]
    model: TdoaModel  # what the UAVs measure of it: the world's model at its altitude with its sigma_toa


@dataclass(frozen=True)
class World:
    """The truth, the fleet, the constraints and the measurement physics (`truth` None where the
    emitter's position is not known: the live engine's world)."""

    steps: int  # K
    dt: float  # s
    truth: np.ndarray | None  # (2,) m; None outside a simulation
    positions0: np.ndarray  # (N, 2) m
    headings0: np.ndarray  # (N,) rad
    fleet: motion.Fleet
    constraints: motion.Constraints
    model: TdoaModel  # what the UAVs measure: altitudes, emitter altitude, sigma_toa, c (and how it grows with range)
    outlier_fraction: float = 0.0  # probability that a TOA is late
    outlier_delay: float = 0.0  # s, how late
    position_errors: PositionErrors | None = None  # the UAVs' GNSS errors (sim.sensor_errors); None = exact positions
    clock_errors: ClockErrors | None = None  # the receivers' clock offsets (sim.sensor_errors); None = perfect clocks
    reference: ReferenceEmitter | None = None  # a reference emitter the UAVs also receive; None = none
    # a moving emitter (scenario [emitter] motion = "constant_velocity"): its velocity at the start (2,) [m/s]
    # and the acceleration std [m/s^2] per axis held over each step; None = static
    truth_velocity: np.ndarray | None = None
    truth_acceleration_std: float = 0.0

    @property
    def moving(self) -> bool:
        """The emitter moves (constant velocity, models.transition.ConstantVelocity)."""
        return self.truth_velocity is not None

    @property
    def n_uav(self) -> int:
        return self.fleet.n

    @property
    def emitter_altitude(self) -> float:
        return self.model.emitter_altitude

    @property
    def times(self) -> np.ndarray:
        """t_k = k T for k = 0..K [s]."""
        return np.arange(self.steps + 1) * self.dt


@dataclass(frozen=True)
class Estimation:
    """The estimator and what it is told: the prior, the transition model, the gate."""

    prior_mean: np.ndarray  # (n,) [m, m/s]: (2,) the position; (4,) with a velocity (a moving emitter)
    prior_cov: np.ndarray  # (n, n) [m^2, m^2/s^2]
    method: str = DEFAULT_ESTIMATOR  # name in estimators.ESTIMATORS
    params: EstimatorParams = field(
        default_factory=lambda: default_params(DEFAULT_ESTIMATOR)
    )  # the method's parameter class
    # how the state moves between steps: RandomWalk(process_noise [m^2/s]), Q = process_noise dt I per step
    transition: TransitionModel = field(default_factory=RandomWalk)
    gate: float | None = None  # chi-square probability of the NIS gate; None = off
    gate_patience: int = 5  # consecutive rejections after which a run restarts from the prior (0 = never)
    model: MeasurementModel | None = None  # the filter's (and planners') measurement model; None = the world's
    height: HeightPrior | None = None  # the prior on an unknown emitter height (estimators.height); None = known
    # the UAVs' GNSS errors whose bias the filter carries as states (estimators.gnss_bias); None = no bias states
    bias: PositionErrors | None = None

    def model_of(self, world: World) -> MeasurementModel:
        """The measurement model the filter and the planners use (with an unknown height: the emitter at
        the prior's mean height)."""
        return world.model if self.model is None else self.model

    def estimator(self) -> Estimator:
        """The estimator of `method`, with the GNSS biases as states when `bias`, as a bank over the height nodes when the height is unknown."""
        est = get_estimator(self.method)
        if self.prior_mean.shape[-1] > 2 and self.bias is None:  # a moving emitter: [x, y, vx, vy]
            est = position_marginal(est, self.prior_mean.shape[-1])
        if self.bias is not None:  # the scenario refuses a bias together with an unknown height
            est = with_gnss_bias(est, self.bias.bias_std, self.bias.bias_tau, self.bias.std**2)
        return est if self.height is None else height_bank(est, self.height)


@dataclass(frozen=True)
class Problem:
    """One scenario, ready to simulate."""

    world: World
    estimation: Estimation
    seed: int = 0  # of the random streams (foxhunt.random_streams)
    planner_options: PlannerOptions = PlannerOptions()

    # The quantities nearly every caller needs, without the path.
    @property
    def steps(self) -> int:
        return self.world.steps

    @property
    def dt(self) -> float:
        return self.world.dt

    @property
    def n_uav(self) -> int:
        return self.world.n_uav

    @property
    def times(self) -> np.ndarray:
        return self.world.times


# --------------------------------------------------------------------------- random draws


def run_stream(seed: int, run_index: int) -> np.random.Generator:
    """The TOA-noise stream of run m: SeedSequence(seed, spawn_key=(m,)) (foxhunt.random_streams)."""
    return random_streams.stream(seed, run_index, random_streams.TOA_NOISE)


def standard_normals(problem: Problem, run_indices: np.ndarray | Sequence[int]) -> np.ndarray:
    """The standard normal TOA draws of the given runs, (M, K, N): toa_noise is sigma_toa times these."""
    return random_streams.standard_normals(problem.seed, run_indices, (problem.steps, problem.n_uav))


def toa_noise(problem: Problem, run_indices: np.ndarray | Sequence[int]) -> np.ndarray:
    """TOA noise of the given runs, (M, K, N) [s]."""
    return problem.world.model.sigma_toa * standard_normals(problem, run_indices)


def outlier_delays(problem: Problem, run_indices: np.ndarray | Sequence[int]) -> np.ndarray:
    """Extra TOA delays of the given runs, (M, K, N) [s]: each TOA is late by outlier_delay
    with probability outlier_fraction, decided by run m's own stream (random_streams.OUTLIERS):
    SeedSequence(seed, spawn_key=(m, 2)).random((K, N)) < outlier_fraction, so the clean
    noise (spawn_key=(m,)) is the same with and without outliers."""
    w = problem.world
    late = (
        random_streams.uniforms(problem.seed, run_indices, random_streams.OUTLIERS, (w.steps, w.n_uav))
        < w.outlier_fraction
    )
    return w.outlier_delay * late.astype(float)
