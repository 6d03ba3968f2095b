"""The closed loop (SPEC section 5), batched over runs.

One step k = 1..K, batched over M runs:
  P^- = P_{k-1} + Q;  the planner picks psi_k from (p_hat_{k-1}, P^-, s_{k-1}, psi_{k-1});
  s_k = s_{k-1} + v T [cos psi_k, sin psi_k];  z_k is measured at s_k from the truth;
  the estimator ([estimator] method; EKF by default) updates to (p_hat_k, P_k), unless z_k
  is physically impossible (the model's `impossible`) or the gate rejects it;
  J_k = J_{k-1} + H(p, s_k)^T R^-1 H(p, s_k).
With the measurement-error keys: the TOA noise grows with the true slant ranges (the model's error_std), J_k
adds the Gaussian's full Fisher information (models.information.gaussian_information), and the UAVs report
s_k while they measure at s_k - e_k (their GNSS errors, sim.sensor_errors, which also gives J_k);
the estimator and the planner use the estimation's model (`Estimation.model_of`). With receiver
clock offsets every TOA is late by its receiver's offset b_k (sim.sensor_errors); with a reference
emitter the UAVs take its TOAs too (the same offsets, its own noise), and a filter whose model is
calibrated takes z calibrated against it (what the UAVs report becomes the filter's measurement by
models.report, as in `plan` and `locate`); J_k is then the joint bound over [p, offsets]
(sensor_errors.ClockBound).

Run m's random numbers come from its own streams (foxhunt.random_streams), so run m has the
same numbers alone, in any batch or on any worker, and every planner sees the same noise.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import replace
from typing import Any, NamedTuple

import numpy as np

from foxhunt import estimators, random_streams
from foxhunt.estimators import height as height_mod
from foxhunt.linalg import inv2, posterior_covariance, symmetrize
from foxhunt.models.information import gaussian_information
from foxhunt.models.noisy_tdoa import sensor_jacobian
from foxhunt.models.report import SensorReport, measurement
from foxhunt.models.transition import ConstantVelocity, position, position_cov, velocity
from foxhunt.planning import criteria, motion, planners
from foxhunt.scenario import ScenarioError
from foxhunt.sim import fastgsf, fastloop, metrics, sensor_errors
from foxhunt.sim.problem import Problem, outlier_delays, standard_normals
from foxhunt.sim.results import SimResult, Trajectories

NUMBA_SLICE = 8192  # runs per call of the compiled loop


class PlannedStep(NamedTuple):
    """The planning half of one step, batched over M runs."""

    predicted: Any  # the estimator's predicted state (P^- = P + Q), what the planner saw
    headings: np.ndarray  # psi_k (M, N) [rad], steered onto the turn arcs and the constraints
    positions: np.ndarray  # s_k (M, N, 2) [m]
    infeasible: np.ndarray  # (M,) bool: no heading met every constraint
    seconds: float  # wall time of planning and steering


def simulate(
    problem: Problem,
    planner: str,
    criterion: str,
    run_indices: np.ndarray | Sequence[int],
    keep_trajectories: bool = True,
    progress: Callable[[int], None] | None = None,
    backend: str = "numpy",
) -> SimResult:
    """Run the closed loop for the given runs at once (batched over runs).

    backend "numba" runs what foxhunt.sim.fastloop supports (gradient with D, A or E,
    the plain EKF, two UAVs, no trajectories) and what foxhunt.sim.fastgsf supports (the
    Gaussian-sum filter, gradient or search with D, A or E, two or three UAVs, no trajectories)
    compiled and on all cores, the rest on numpy; it needs the optional extra `fast`. Its
    plan_seconds is NaN (not measured).
    """
    t_start = time.perf_counter()
    run_indices = np.asarray(run_indices, dtype=int)
    if backend not in ("numpy", "numba"):
        raise ValueError(f"unknown backend {backend!r}; choose from numpy, numba")
    if problem.world.truth is None:
        raise ValueError("simulate: the world has no truth (the emitter's position): build it with truth=True")
    moving = problem.world.moving
    if moving and planner in UNMOVED_PLANNERS:
        raise ScenarioError(
            f'planner {planner!r} does not plan for a moving emitter yet ([emitter] motion = "constant_velocity"); '
            "choose gradient, search or a baseline"
        )
    if backend == "numba" and fastloop.supports(problem, planner, criterion, keep_trajectories):
        return _simulate_numba(problem, planner, criterion, run_indices, progress, t_start)
    if backend == "numba" and fastgsf.supports(problem, planner, criterion, keep_trajectories):
        return _simulate_numba(problem, planner, criterion, run_indices, progress, t_start, fastgsf.closed_loop)
    plan = planners.get_planner(planner)
    criteria.get_criterion(criterion)
    world, setup = problem.world, problem.estimation
    m, n, kk = len(run_indices), world.n_uav, world.steps
    model, fmodel = world.model, setup.model_of(world)  # the truth's, the filter's and planner's
    r_inv = np.linalg.inv(model.noise_cov(world.truth, world.positions0)) if model.constant_noise else None
    pe = world.position_errors
    offsets = None if pe is None else sensor_errors.draw_offsets(problem.seed, run_indices, kk, world.dt, pe)
    ce, ref = world.clock_errors, world.reference
    clocks = None if ce is None else sensor_errors.draw_clock_offsets(problem.seed, run_indices, kk, world.dt, n, ce)
    ref_normals = None if ref is None else reference_normals(problem, run_indices)

    normals = standard_normals(problem, run_indices)  # (M, K, N): the sensors' errors in units of their std
    late = outlier_delays(problem, run_indices) if world.outlier_fraction > 0.0 else None
    assert world.truth is not None  # checked above
    truth = np.broadcast_to(world.truth, (m, 2))
    motion_truth = None if not moving else _MovingTruth(problem, run_indices)
    filt, fparams = setup.estimator(), setup.params
    gate = estimators.Gate.make(setup.gate, setup.gate_patience, setup.prior_mean, setup.prior_cov, m)
    state = filt.init(setup.prior_mean, setup.prior_cov, run_indices, problem.seed, fparams)
    est, cov = filt.moments(state)
    s = np.broadcast_to(world.positions0, (m, n, 2)).copy()
    psi = np.broadcast_to(world.headings0, (m, n)).copy()
    info = np.broadcast_to(inv2(position_cov(setup.prior_cov)), (m, 2, 2)).copy()
    bound = _Bound(model, pe, setup.prior_cov, world.dt, m, ce, n, setup.height)
    ctx = plan_context(problem, criterion, psi, told_truth=True)

    sums = metrics.MetricSums.zeros(kk, runs=m)
    sums.add(0, est, cov, truth, info)
    tr = Trajectories.empty(m, kk, n) if keep_trajectories else None
    if tr is not None:
        _record(tr, 0, s, psi, est, cov, info, truth, motion_truth, state)

    plan_seconds = 0.0
    for k in range(1, kk + 1):
        step = plan_step(problem, plan, ctx, filt, fparams, state, k, s, psi)
        state, psi, s = step.predicted, step.headings, step.positions
        est, cov_prior = filt.moments(state)
        plan_seconds += step.seconds
        if tr is not None:  # only recorded, so only computed when kept
            tr.criterion[:, k] = criteria.criterion_value(criterion, cov_prior, est, s, fmodel)

        if motion_truth is not None:  # the emitter moves over the step, then the UAVs hear it
            truth = motion_truth.advance(k)
        s_true = s if offsets is None else s - offsets[:, k - 1]  # the UAVs report s, they are at s - e
        errors = model.error_std(truth, s_true) * normals[:, k - 1]
        if late is not None:
            errors = errors + late[:, k - 1]
        if clocks is not None:
            errors = errors + clocks[:, k - 1]
        z, lin_true = model.measure(truth, s_true, errors)  # and H at the truth, for J
        lin_ref = z_ref = None
        if ref is not None:  # the reference's TOAs: the same clocks, its own noise
            assert ref_normals is not None  # drawn with the reference
            p_ref = np.broadcast_to(ref.position, (m, 2))
            e_ref = ref.model.error_std(p_ref, s_true) * ref_normals[:, k - 1]
            z_ref, lin_ref = ref.model.measure(p_ref, s_true, e_ref if clocks is None else e_ref + clocks[:, k - 1])
        # what the UAVs report (where they think they were, z and the reference's) -> the filter's measurement
        meas = measurement(fmodel, SensorReport(s, measured=z, measured_reference=z_ref))
        upd = gate.update(filt, state, meas.z, meas.s, meas.model, fparams)
        state = upd.state
        est, cov = filt.moments(state)
        if motion_truth is not None:
            info = motion_truth.bound_step(lin_true)
        elif bound.plain:
            info = metrics.information_step(
                info, lin_true.jac, np.linalg.inv(lin_true.noise) if r_inv is None else r_inv
            )
        else:
            info = bound.step(info, truth, s_true, lin_true, lin_ref)

        sums.add(k, est, cov, truth, info)
        sums.infeasible += int(step.infeasible.sum())
        sums.rejected[k] += int(upd.rejected.sum())
        sums.restarted += int(upd.restarted.sum())
        sums.degenerate += int(upd.degenerate.sum())
        sums.impossible += int(upd.impossible.sum())
        if tr is not None:
            _record(tr, k, s, psi, est, cov, info, truth, motion_truth, state)
            tr.z[:, k] = z
            tr.nis[:, k] = upd.nis
            tr.rejected[:, k] = upd.rejected
            tr.restarted[:, k] = upd.restarted
            tr.degenerate[:, k] = upd.degenerate
            tr.impossible[:, k] = upd.impossible
            tr.infeasible[:, k] = step.infeasible
        if progress is not None:
            progress(1)

    return SimResult(
        planner=planner,
        criterion=criterion,
        run_indices=run_indices,
        sums=sums,
        plan_seconds=plan_seconds,
        run_seconds=time.perf_counter() - t_start,
        trajectories=tr,
        height=None
        if bound.height is None or setup.height is None
        else height_result(state, bound.height.info3, setup.height.std),
    )


def height_result(state, info3: np.ndarray, prior_std: float) -> dict[str, Any]:
    """The unknown height's outcome of M runs: the posterior's mean and std (M,) [m], the bound
    ((J3^-1)_zz)^(1/2) (M,) [m] and the observability warning (estimators.height), at the end."""
    mean, std = height_mod.height_moments(state)
    bound = height_mod.height_bound(info3)
    return {"mean": mean, "std": std, "bound": bound, "warning": height_mod.height_observability(bound, prior_std)}


def merge_height_results(parts: list[dict], prior_std: float) -> dict:
    """height_result of consecutive chunks of runs, as one: the arrays concatenated, the warning again."""
    out = {k: np.concatenate([p[k] for p in parts]) for k in ("mean", "std", "bound")}
    return {**out, "warning": height_mod.height_observability(out["bound"], prior_std)}


def plan_context(
    problem: Problem, criterion: str, initial_headings: np.ndarray, told_truth: bool = False
) -> planners.PlanContext:
    """What the planner sees fixed over a run, for the runs of initial_headings (M, N) [rad];
    the true emitter position only when told_truth (simulation: for clairvoyant)."""
    world, setup = problem.world, problem.estimation
    m = len(initial_headings)
    return planners.PlanContext(
        fleet=world.fleet,
        constraints=world.constraints,
        criterion=criterion,
        model=setup.model_of(world),
        prior_mean=np.broadcast_to(position(setup.prior_mean), (m, 2)),
        initial_headings=initial_headings.copy(),
        options=problem.planner_options,
        process_cov=position_cov(setup.transition.covar(world.dt)),
        steps=world.steps,
        truth=np.broadcast_to(world.truth, (m, 2)) if told_truth and world.truth is not None else None,
    )


def plan_step(
    problem: Problem,
    plan: planners.Planner,
    ctx: planners.PlanContext,
    filt: estimators.Estimator,
    params: Any,
    state: Any,
    k: int,
    s: np.ndarray,
    psi: np.ndarray,
) -> PlannedStep:
    """The planning half of step k (shared by simulate and the real-time engine).

    P^- = the estimator's prediction of state; the planner's desired headings from
    (p_hat_{k-1}, P^-, s_{k-1}, psi_{k-1}), steered onto the turn arcs and the constraints,
    and the UAVs moved. s (M, N, 2) [m], psi (M, N) [rad].
    """
    pred = filt.predict(state, problem.estimation.transition, problem.world.dt, params)
    mean, cov = filt.moments(pred)
    t0 = time.perf_counter()
    if height_mod.is_bank(
        pred
    ):  # the criteria see the height's uncertainty (models.height_nuisance.HeightNuisanceModel)
        assert problem.estimation.height is not None  # a bank only with a height prior
        ctx = replace(ctx, model=height_mod.planning_model(ctx.model, pred, plan.name, problem.estimation.height))
    desired = plan.fn(planners.PlanState(k, mean, cov, s, psi), ctx)
    world = problem.world
    psi, s, infeasible = motion.steer_and_advance(desired, psi, s, mean, world.fleet, world.constraints)
    return PlannedStep(pred, psi, s, infeasible, time.perf_counter() - t0)


def _simulate_numba(problem, planner, criterion, run_indices, progress, t_start, kernel=None) -> SimResult:
    """simulate() on a compiled loop: fastloop.closed_loop (the EKF; kernel None) or `kernel`
    (fastgsf.closed_loop, called with the planner too); runs it hands back (a clamped waypoint
    infeasible, a range difference past the baseline, a degenerate update) go to numpy."""
    kk = problem.steps
    planners.get_planner(planner)
    sums, handed_back = metrics.MetricSums.zeros(kk), []
    # In slices of NUMBA_SLICE runs: the draws and the per-run values (~10 KB per run
    # at K = 300) of one slice at a time, whatever the number of runs.
    for start in range(0, len(run_indices), NUMBA_SLICE):
        idx = run_indices[start : start + NUMBA_SLICE]
        normals = standard_normals(problem, idx)
        if kernel is None:
            values, failed = fastloop.closed_loop(problem, criterion, normals, motion.FEASIBILITY_TOL)
        else:
            values, failed = kernel(problem, planner, criterion, normals, motion.FEASIBILITY_TOL)
        done = values[..., ~failed] if failed.any() else values
        part = metrics.MetricSums.zeros(kk, runs=done.shape[-1])
        if not fastloop.add_values_to(part, done):  # MetricSums.from_values, compiled, unless non-finite
            part = metrics.MetricSums.from_values(done)
        sums = sums.merge(part)
        handed_back.append(idx[failed])
    rest = np.concatenate(handed_back)
    if rest.size:
        sums = sums.merge(simulate(problem, planner, criterion, rest, keep_trajectories=False).sums)
    if progress is not None:
        progress(kk)
    return SimResult(
        planner=planner,
        criterion=criterion,
        run_indices=run_indices,
        sums=sums,
        plan_seconds=float("nan"),
        run_seconds=time.perf_counter() - t_start,
    )


# the planners that plan several steps ahead with a static emitter's information (or are told its
# one position): refused for a moving emitter until they predict its motion
UNMOVED_PLANNERS = ("horizon", "mission", "clairvoyant")


class _MovingTruth:
    """A constant-velocity emitter's truth over the runs and its posterior Cramér-Rao bound.

    The truth: x_k = x_{k-1} + v_{k-1} T + a_k T^2 / 2, v_k = v_{k-1} + a_k T with a_k = sigma_a n_k,
    n_k run m's random_streams.EMITTER_ACCELERATION draws (K, 2). The bound (Tichavsky, Muravchik &
    Nehorai 1998) for this linear-Gaussian motion and additive measurement noise is, in its
    covariance form, the Kalman covariance recursion with H at the true positions:
    B_k^- = F B_{k-1} F^T + Q, B_k = (B_k^-^-1 + H_k^T R^-1 H_k)^-1 (computed as the Kalman update,
    valid for a singular B^-: a known velocity, no acceleration), B_0 the prior's; its position block
    is what trajectory.csv's bound measures. With no velocity, no velocity prior std and no
    acceleration it is the static bound (P_0^-1 + sum H^T R^-1 H)^-1.
    """

    def __init__(self, problem: Problem, run_indices: np.ndarray):
        world, setup = problem.world, problem.estimation
        assert world.truth is not None and world.truth_velocity is not None  # a moving world's truth
        m = len(run_indices)
        self.dt = world.dt
        self.sigma_a = world.truth_acceleration_std
        self.position = np.broadcast_to(world.truth, (m, 2)).copy()
        self.velocity = np.broadcast_to(world.truth_velocity, (m, 2)).copy()
        self.normals = random_streams.normals(
            problem.seed, run_indices, random_streams.EMITTER_ACCELERATION, (world.steps, 2)
        )
        truth_model = ConstantVelocity(self.sigma_a)
        self.f, self.q = truth_model.matrix(self.dt), truth_model.covar(self.dt)
        self.cov = np.broadcast_to(setup.prior_cov, (m, 4, 4)).copy()

    def advance(self, k: int) -> np.ndarray:
        """The truth's positions (M, 2) [m] at step k (from step k - 1's)."""
        a = self.sigma_a * self.normals[:, k - 1]
        self.position = self.position + self.velocity * self.dt + a * (0.5 * self.dt * self.dt)
        self.velocity = self.velocity + a * self.dt
        return self.position

    def bound_step(self, lin_true) -> np.ndarray:
        """The bound's step with the linearization at the truth; -> the position block's inverse (M, 2, 2),
        the information the metrics take (their bound is sqrt(trace of its inverse))."""
        prior = symmetrize(self.f @ self.cov @ self.f.T + self.q)
        jac = lin_true.jac
        h = np.concatenate([jac, np.zeros(jac.shape[:-1] + (2,))], axis=-1)
        self.cov = posterior_covariance(prior, h, lin_true.noise)
        return inv2(self.cov[:, :2, :2])


class _Bound:
    """J_k's step where it is not plain J + H^T R^-1 H (sim.sensor_errors, models.information.gaussian_information):
    R depends on the geometry (NoisyTdoaModel: its spread term too), or the UAVs' positions are
    uncertain (R + J_s Sigma_w J_s^T at the truth; with a bias, sensor_errors.BiasBound), or the
    receivers' clocks are off (sensor_errors.ClockBound, with the reference's measurements if any), or the
    emitter's height is unknown (estimators.height.HeightBound: the 3x3 recursion over [p, z_e], its
    horizontal Schur complement; the scenario refuses it with position errors or clock offsets)."""

    def __init__(
        self,
        model,
        pe: sensor_errors.PositionErrors | None,
        prior_cov: np.ndarray,
        dt: float,
        runs: int,
        ce: sensor_errors.ClockErrors | None = None,
        n: int = 2,
        height: height_mod.HeightPrior | None = None,
    ):
        self.model = model
        self.height = None if height is None else height_mod.HeightBound(model, prior_cov, height.std, runs)
        self.plain = pe is None and ce is None and height is None and model.plain
        self.bias, self.exact, self.clock = None, pe is None, None
        if pe is not None:
            self.model = model.with_position_var(pe.std**2)
            if pe.has_bias:
                self.bias = sensor_errors.BiasBound(prior_cov, pe, dt, runs)
        if ce is not None:  # the scenario refuses clock offsets with a GNSS bias
            self.clock = sensor_errors.ClockBound(prior_cov, ce, dt, model.c, n, runs)

    def step(self, info: np.ndarray, truth: np.ndarray, s_true: np.ndarray, lin_true, lin_ref=None) -> np.ndarray:
        """J_k from J_{k-1} = info (M, 2, 2), the truth (M, 2), the true positions s_true (M, N, 2) and the
        linearizations at the truth of the emitter's and (None: no reference) the reference's measurement."""
        if self.height is not None:
            return self.height.step(lin_true, truth, s_true)
        lin = lin_true if self.exact else self.model.linearize(truth, s_true)  # R + J_s Sigma_w J_s^T
        if self.clock is not None:
            self.clock.step(lin.jac, lin.noise, None if lin_ref is None else lin_ref.noise)
            return self.clock.information()
        if self.bias is None:
            return info + gaussian_information(lin.jac, lin.noise, self.model.noise_jacobian(lin))
        self.bias.step(lin.jac, sensor_jacobian(lin.aux[0]), lin.noise)
        return self.bias.information()


def reference_normals(problem: Problem, run_indices: np.ndarray) -> np.ndarray:
    """The standard normal draws of the reference emitter's TOA noise, (M, K, N): run m's stream
    random_streams.REFERENCE_TOA, standard_normal((K, N))."""
    shape = (problem.steps, problem.n_uav)
    return random_streams.normals(problem.seed, run_indices, random_streams.REFERENCE_TOA, shape)


def _record(tr: Trajectories, k: int, s, psi, est, cov, info, truth, moving: _MovingTruth | None, state) -> None:
    """Step k's row of every run: the UAVs, the estimate, the bound and the truth (M, 2) [m]; with a moving
    emitter its velocity and the estimator state's."""
    tr.truth[:, k] = truth
    if moving is not None:
        tr.true_velocity[:, k] = moving.velocity
        tr.est_velocity[:, k] = velocity(state.mean)
    tr.positions[:, k] = s
    tr.headings[:, k] = psi
    tr.est[:, k] = est
    tr.cov[:, k] = cov
    tr.bound[:, k] = np.sqrt(metrics.bound_trace(info))
