"""Closed loop and Monte Carlo (SPEC section 5).

One step k = 1..K, batched over M runs:
  P^- = P_{k-1} + Q;  the planner picks psi_k from (p_hat_{k-1}, P^-, s_{k-1}, psi_{k-1});
  s_k = s_{k-1} + v T [cos psi_k, sin psi_k];  z_k is measured at s_k from the truth;
  the estimator ([estimator] method; EKF by default) updates to (p_hat_k, P_k), unless the
  gate rejects z_k;  J_k = J_{k-1} + H(p, s_k)^T R^-1 H(p, s_k).

Random numbers: run m draws its TOA noise from its own stream,
  rng_m = numpy.random.default_rng(numpy.random.SeedSequence(seed, spawn_key=(m,)))
  n = sigma_toa * rng_m.standard_normal((K, N))     # n[k-1, i-1] is n_k^i [s]
(the m-th child of SeedSequence(seed).spawn), so run m has the same numbers alone,
in any batch or on any worker, and every planner sees the same noise (common
random numbers). Other draws of run m have their own streams, so they leave the TOA
noise alone: the particle filter SeedSequence(seed, spawn_key=(m, 1)), the outliers
SeedSequence(seed, spawn_key=(m, 2)).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from foxhunt import estimators
from foxhunt.linalg import inv2
from foxhunt.models import tdoa
from foxhunt.planning import criteria, motion, planners
from foxhunt.scenario import Scenario
from foxhunt.sim import fastloop, metrics


@dataclass(frozen=True)
class Problem:
    """A scenario resolved into arrays (SI units, radians)."""

    steps: int  # K
    dt: float  # s
    c: float  # m/s
    seed: int
    truth: np.ndarray  # (2,) m
    emitter_altitude: float  # m
    prior_mean: np.ndarray  # (2,) m
    prior_cov: np.ndarray  # (2, 2) m^2
    process_noise: float  # m^2 per step
    sigma_toa: float  # s
    noise_cov: np.ndarray  # R (N-1, N-1) m^2
    positions0: np.ndarray  # (N, 2) m
    headings0: np.ndarray  # (N,) rad
    fleet: motion.Fleet
    constraints: motion.Constraints
    estimator: str = "ekf"  # name in estimators.ESTIMATORS
    estimator_params: estimators.Params = field(default_factory=estimators.Params)
    gate: float | None = None  # chi-square probability of the NIS gate; None = off
    gate_patience: int = 5  # consecutive rejections after which a run restarts from the prior (0 = never)
    outlier_fraction: float = 0.0  # probability that a TOA is late
    outlier_delay: float = 0.0  # s, how late
    planner_options: planners.PlannerOptions = planners.PlannerOptions()

    @classmethod
    def from_scenario(cls, sc: Scenario) -> "Problem":
        cons = sc.constraints
        n = len(sc.uav)
        return cls(
            steps=sc.steps,
            dt=sc.dt,
            c=sc.propagation_speed,
            seed=sc.seed,
            truth=np.array(sc.emitter.position, dtype=float),
            emitter_altitude=sc.emitter.altitude,
            prior_mean=np.array(sc.prior.mean, dtype=float),
            prior_cov=sc.prior.matrix(),
            process_noise=sc.estimator.process_noise,
            sigma_toa=sc.measurement.sigma_toa,
            noise_cov=tdoa.noise_covariance(n, sc.measurement.sigma_toa, sc.propagation_speed),
            positions0=np.array([u.position for u in sc.uav], dtype=float),
            headings0=np.deg2rad([u.heading for u in sc.uav]),
            fleet=motion.Fleet(
                speed=np.array([u.speed for u in sc.uav], dtype=float),
                max_turn_rate=np.deg2rad([u.max_turn_rate for u in sc.uav]),
                altitude=np.array([u.altitude for u in sc.uav], dtype=float),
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
            estimator=sc.estimator.method,
            estimator_params=sc.estimator.params(),
            gate=sc.estimator.gate,
            gate_patience=sc.estimator.gate_patience,
            outlier_fraction=sc.measurement.outlier_fraction,
            outlier_delay=sc.measurement.outlier_delay,
            planner_options=sc.planner.options(),
        )

    @property
    def n_uav(self) -> int:
        return self.fleet.n

    @property
    def times(self) -> np.ndarray:
        """t_k = k T for k = 0..K [s]."""
        return np.arange(self.steps + 1) * self.dt


def run_stream(seed: int, run_index: int) -> np.random.Generator:
    """The random stream of run m (see module doc)."""
    return np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(run_index,)))


def toa_noise(problem: Problem, run_indices: np.ndarray) -> np.ndarray:
    """TOA noise of the given runs, (M, K, N) [s]."""
    return problem.sigma_toa * standard_normals(problem, run_indices)


def standard_normals(problem: Problem, run_indices: np.ndarray) -> np.ndarray:
    """The standard normal draws of the given runs, (M, K, N): toa_noise is sigma_toa times these.

    Each row is run_stream(seed, m).standard_normal((K, N)), bit for bit; the
    streams' PCG64 states are computed for all runs at once (_pcg64_states) and
    loaded into one generator in turn, which is several times faster than
    building a SeedSequence and a Generator per run.
    """
    run_indices = np.asarray(run_indices, dtype=np.int64)
    out = np.empty((len(run_indices), problem.steps, problem.n_uav))
    small = (run_indices >= 0) & (run_indices < 2**32)  # spawn keys of one 32-bit word
    bit_gen = np.random.PCG64()
    gen = np.random.Generator(bit_gen)
    for row, (state, inc) in zip(np.flatnonzero(small), _pcg64_states(problem.seed, run_indices[small])):
        bit_gen.state = {"bit_generator": "PCG64", "state": {"state": state, "inc": inc}, "has_uint32": 0, "uinteger": 0}
        gen.standard_normal(out=out[row])
    for row in np.flatnonzero(~small):
        run_stream(problem.seed, int(run_indices[row])).standard_normal(out=out[row])
    return out


# numpy's SeedSequence (pool of 4 uint32 words) and PCG64 seeding, constants as in numpy.
_INIT_A, _MULT_A, _INIT_B, _MULT_B = 0x43B0D7E5, 0x931E8875, 0x8B51F9DD, 0x58F38DED
_MIX_MULT_L, _MIX_MULT_R, _MASK32 = 0xCA01F9DD, 0x4973F715, 0xFFFFFFFF
_PCG_MULT, _MASK128 = (2549297995355413924 << 64) + 4865540595714422341, (1 << 128) - 1


def _pcg64_states(seed: int, runs: np.ndarray) -> list[tuple[int, int]]:
    """(state, inc) of PCG64(SeedSequence(seed, spawn_key=(m,))) for runs m (M,) < 2^32.

    SeedSequence's entropy mixing and generate_state(4, uint64), evaluated on
    uint32 arrays over all runs at once (the hash constants evolve the same for
    every run); then PCG64's seeding: inc = 2 initseq + 1, state = (inc + initstate) a + inc.
    """
    u32 = np.uint32

    def hashmix(value, h):
        value = value ^ u32(h)
        h = (h * _MULT_A) & _MASK32
        value = value * u32(h)
        return value ^ (value >> u32(16)), h

    def mix(x, y):
        res = u32(_MIX_MULT_L) * x - u32(_MIX_MULT_R) * y
        return res ^ (res >> u32(16))

    seed_words = [(seed >> (32 * i)) & _MASK32 for i in range(max(1, (int(seed).bit_length() + 31) // 32))]
    seed_words += [0] * (4 - len(seed_words))  # padded to the pool size, as there is a spawn key
    entropy = [np.full(len(runs), w, dtype=u32) for w in seed_words] + [runs.astype(u32)]
    with np.errstate(over="ignore"):  # arithmetic mod 2^32 is the point
        h, pool = _INIT_A, []
        for i in range(4):
            v, h = hashmix(entropy[i], h)
            pool.append(v)
        for src in range(4):
            for dst in range(4):
                if src != dst:
                    v, h = hashmix(pool[src], h)
                    pool[dst] = mix(pool[dst], v)
        for src in range(4, len(entropy)):
            for dst in range(4):
                v, h = hashmix(entropy[src], h)
                pool[dst] = mix(pool[dst], v)
        h, words = _INIT_B, []
        for i in range(8):
            v = pool[i % 4] ^ u32(h)
            h = (h * _MULT_B) & _MASK32
            v = v * u32(h)
            words.append((v ^ (v >> u32(16))).astype(np.uint64))
    w64 = [(words[2 * i] | (words[2 * i + 1] << np.uint64(32))).tolist() for i in range(4)]
    out = []
    for s_hi, s_lo, i_hi, i_lo in zip(*w64):
        inc = ((((i_hi << 64) | i_lo) << 1) | 1) & _MASK128
        out.append(((((inc + ((s_hi << 64) | s_lo)) & _MASK128) * _PCG_MULT + inc) & _MASK128, inc))
    return out


def outlier_delays(problem: Problem, run_indices: np.ndarray) -> np.ndarray:
    """Extra TOA delays of the given runs, (M, K, N) [s]: each TOA is late by outlier_delay
    with probability outlier_fraction, decided by run m's own stream
    SeedSequence(seed, spawn_key=(m, 2)).random((K, N)) < outlier_fraction, so the clean
    noise (spawn_key=(m,)) is the same with and without outliers."""
    shape = (problem.steps, problem.n_uav)
    late = [
        np.random.default_rng(np.random.SeedSequence(problem.seed, spawn_key=(int(m), 2))).random(shape)
        < problem.outlier_fraction
        for m in run_indices
    ]
    return problem.outlier_delay * np.stack(late).astype(float) if late else np.zeros((0, *shape))


@dataclass
class Trajectories:
    """Everything per run and step k = 0..K (row 0: the start and the prior)."""

    positions: np.ndarray  # (M, K+1, N, 2) m
    headings: np.ndarray  # (M, K+1, N) rad
    z: np.ndarray  # (M, K+1, N-1) m, NaN at k = 0
    est: np.ndarray  # (M, K+1, 2) m
    cov: np.ndarray  # (M, K+1, 2, 2) m^2
    criterion: np.ndarray  # (M, K+1), NaN at k = 0
    bound: np.ndarray  # (M, K+1) m, sqrt(trace J_k^-1)
    nis: np.ndarray  # (M, K+1) normalized innovation squared, NaN at k = 0
    infeasible: np.ndarray  # (M, K+1) bool
    rejected: np.ndarray  # (M, K+1) bool, the gate rejected z_k (no update)
    restarted: np.ndarray  # (M, K+1) bool, the estimator restarted from the prior at k (gate lock-out)


@dataclass
class SimResult:
    planner: str
    criterion: str
    run_indices: np.ndarray  # (M,)
    sums: metrics.MetricSums
    plan_seconds: float  # wall time in the planner and steering, all steps
    run_seconds: float  # wall time of the whole closed loop
    trajectories: Trajectories | None = field(default=None, repr=False)

    @property
    def runs(self) -> int:
        return len(self.run_indices)


def simulate(
    problem: Problem,
    planner: str,
    criterion: str,
    run_indices: np.ndarray | list[int],
    keep_trajectories: bool = True,
    progress: Callable[[int], None] | None = None,
    backend: str = "numpy",
) -> SimResult:
    """Run the closed loop for the given runs at once (batched over runs).

    backend "numba" runs what foxhunt.fastloop supports (gradient with D, A or E,
    the plain EKF, two UAVs, no trajectories) compiled and on all cores, the rest on numpy;
    it needs the optional extra `fast`. Its plan_seconds is NaN (not measured).
    """
    t_start = time.perf_counter()
    run_indices = np.asarray(run_indices, dtype=int)
    if backend not in ("numpy", "numba"):
        raise ValueError(f"unknown backend {backend!r}; choose from numpy, numba")
    if backend == "numba" and fastloop.supports(problem, planner, criterion, keep_trajectories):
        return _simulate_numba(problem, planner, criterion, run_indices, progress, t_start)
    plan = planners.get_planner(planner)
    criteria.get_criterion(criterion)
    m, n, kk = len(run_indices), problem.n_uav, problem.steps
    alt, z_e, r, c = problem.fleet.altitude, problem.emitter_altitude, problem.noise_cov, problem.c
    r_inv = np.linalg.inv(r)

    noise = toa_noise(problem, run_indices)
    if problem.outlier_fraction > 0.0:
        noise = noise + outlier_delays(problem, run_indices)
    truth = np.broadcast_to(problem.truth, (m, 2))
    filt, fparams = estimators.get_estimator(problem.estimator), problem.estimator_params
    gate = estimators.Gate.make(problem.gate, problem.gate_patience, problem.prior_mean, problem.prior_cov, m)
    state = filt.init(problem.prior_mean, problem.prior_cov, run_indices, problem.seed, fparams)
    est, cov = state.mean, state.cov
    s = np.broadcast_to(problem.positions0, (m, n, 2)).copy()
    psi = np.broadcast_to(problem.headings0, (m, n)).copy()
    info = np.broadcast_to(inv2(problem.prior_cov), (m, 2, 2)).copy()
    ctx = plan_context(problem, criterion, psi)

    sums = metrics.MetricSums.zeros(kk, runs=m)
    sums.add(0, est, cov, truth, info)
    tr = None
    if keep_trajectories:
        tr = Trajectories(
            positions=np.empty((m, kk + 1, n, 2)),
            headings=np.empty((m, kk + 1, n)),
            z=np.full((m, kk + 1, n - 1), np.nan),
            est=np.empty((m, kk + 1, 2)),
            cov=np.empty((m, kk + 1, 2, 2)),
            criterion=np.full((m, kk + 1), np.nan),
            bound=np.empty((m, kk + 1)),
            nis=np.full((m, kk + 1), np.nan),
            infeasible=np.zeros((m, kk + 1), dtype=bool),
            rejected=np.zeros((m, kk + 1), dtype=bool),
            restarted=np.zeros((m, kk + 1), dtype=bool),
        )
        _record(tr, 0, s, psi, est, cov, info)

    plan_seconds = 0.0
    for k in range(1, kk + 1):
        state, psi, s, infeasible, seconds = plan_step(problem, plan, ctx, filt, fparams, state, k, s, psi)
        est, cov_prior = state.mean, state.cov
        plan_seconds += seconds
        if tr is not None:  # only recorded, so only computed when kept
            tr.criterion[:, k] = criteria.criterion_value(criterion, cov_prior, est, s, alt, z_e, r)

        u_true, r_true = tdoa.unit_vectors(truth, s, alt, z_e)  # for z and for J
        z = tdoa.measure(r_true, noise[:, k - 1], c)
        state, upd, nis, rejected, restarted = gate.update(filt, state, z, s, alt, z_e, r, fparams)
        est, cov = state.mean, state.cov
        info = metrics.information_step(info, tdoa.jacobian_from_units(u_true), r_inv)

        sums.add(k, est, cov, truth, info)
        sums.infeasible += int(infeasible.sum())
        sums.rejected[k] += int(rejected.sum())
        sums.restarted += int(restarted.sum())
        if tr is not None:
            _record(tr, k, s, psi, est, cov, info)
            tr.z[:, k] = z
            tr.nis[:, k] = nis
            tr.rejected[:, k] = rejected
            tr.restarted[:, k] = restarted
            tr.infeasible[:, k] = infeasible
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
    )


def plan_context(problem: Problem, criterion: str, initial_headings: np.ndarray) -> planners.PlanContext:
    """What the planner sees fixed over a run, for the runs of initial_headings (M, N) [rad]."""
    return planners.PlanContext(
        fleet=problem.fleet,
        constraints=problem.constraints,
        criterion=criterion,
        noise_cov=problem.noise_cov,
        emitter_altitude=problem.emitter_altitude,
        prior_mean=np.broadcast_to(problem.prior_mean, (len(initial_headings), 2)),
        initial_headings=initial_headings.copy(),
        options=problem.planner_options,
        process_noise=problem.process_noise,
    )


def plan_step(problem: Problem, plan: planners.Planner, ctx: planners.PlanContext, filt, params, state, k: int,
              s: np.ndarray, psi: np.ndarray):  # fmt: skip
    """The planning half of step k (shared by simulate and the real-time engine).

    P^- = the estimator's prediction of state; the planner's desired headings from
    (p_hat_{k-1}, P^-, s_{k-1}, psi_{k-1}), steered onto the turn arcs and the constraints,
    and the UAVs moved. s (M, N, 2) [m], psi (M, N) [rad]. Returns (the predicted state,
    psi_k (M, N), s_k (M, N, 2), infeasible (M,), wall seconds of planning and steering).
    """
    pred = filt.predict(state, problem.process_noise, params)
    t0 = time.perf_counter()
    desired = plan.fn(planners.PlanState(k, pred.mean, pred.cov, s, psi), ctx)
    psi, s, infeasible = motion.steer_and_advance(desired, psi, s, pred.mean, problem.fleet, problem.constraints)
    return pred, psi, s, infeasible, time.perf_counter() - t0


NUMBA_SLICE = 8192  # runs per call of the compiled loop


def _simulate_numba(problem, planner, criterion, run_indices, progress, t_start) -> SimResult:
    """simulate() on foxhunt.fastloop; runs it hands back (a clamped waypoint infeasible) go to numpy."""
    kk = problem.steps
    planners.get_planner(planner)
    sums, handed_back = metrics.MetricSums.zeros(kk), []
    # In slices of NUMBA_SLICE runs: the draws and the per-run values (~10 KB per run
    # at K = 300) of one slice at a time, whatever the number of runs.
    for start in range(0, len(run_indices), NUMBA_SLICE):
        idx = run_indices[start : start + NUMBA_SLICE]
        values, failed = fastloop.closed_loop(problem, criterion, standard_normals(problem, idx), motion.FEASIBILITY_TOL)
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


def _record(tr: Trajectories, k: int, s, psi, est, cov, info) -> None:
    tr.positions[:, k] = s
    tr.headings[:, k] = psi
    tr.est[:, k] = est
    tr.cov[:, k] = cov
    tr.bound[:, k] = np.sqrt(metrics.bound_trace(info))


def configurations(planner_names: list[str], criterion_names: list[str]) -> list[tuple[str, str]]:
    """Planner x criterion pairs; a planner that ignores the criterion runs once (with the first)."""
    out: list[tuple[str, str]] = []
    for p in planner_names:
        for c in criterion_names if planners.get_planner(p).uses_criterion else criterion_names[:1]:
            if (p, c) not in out:
                out.append((p, c))
    return out


def label(planner: str, criterion: str) -> str:
    """'gradient-D', or just 'orbit' for a planner that ignores the criterion."""
    return f"{planner}-{criterion}" if planners.get_planner(planner).uses_criterion else planner


CHUNK_MEMORY = 256 * 2**20  # bytes: what one chunk of runs may hold in arrays
MAX_CHUNK = 10_000  # runs: past a few thousand, a larger batch is no faster


def default_chunk_size(problem: Problem, keep_trajectories: bool = False) -> int:
    """Runs per chunk: at most MAX_CHUNK, and few enough that a chunk's arrays fit in CHUNK_MEMORY.

    Per run: the TOA noise (K, N), working arrays of a step (a few hundred
    doubles per UAV), the estimator's working memory (the particle filter's particles), and
    with trajectories (K+1) rows of 4N + 8 doubles.
    """
    n, kk = problem.n_uav, problem.steps
    per_run = 8 * (kk * n + 256 * n) + estimators.working_bytes(problem.estimator, problem.estimator_params)
    if keep_trajectories:
        per_run += (kk + 1) * (8 * (4 * n + 8) + 1)
    return max(1, min(MAX_CHUNK, CHUNK_MEMORY // per_run))


def run_chunks(runs: int, chunk_size: int) -> list[range]:
    """Runs 0..runs-1 in consecutive chunks of at most chunk_size."""
    if chunk_size < 1:
        raise ValueError(f"chunk_size must be at least 1, got {chunk_size}")
    return [range(a, min(a + chunk_size, runs)) for a in range(0, runs, chunk_size)]


def concat_trajectories(parts: list[Trajectories]) -> Trajectories:
    """The runs of several Trajectories, in order."""
    return Trajectories(**{name: np.concatenate([getattr(p, name) for p in parts]) for name in vars(parts[0])})


def montecarlo(
    problem: Problem,
    configs: list[tuple[str, str]],
    runs: int,
    keep_trajectories: bool = False,
    progress: Callable[[int], None] | None = None,
    chunk_size: int | None = None,
    on_chunk: Callable[[SimResult], None] | None = None,
    backend: str = "numpy",
) -> list[SimResult]:
    """Runs 0..runs-1 of every (planner, criterion) on common random numbers.

    The runs go in chunks of at most `chunk_size` (default: `default_chunk_size`),
    whose metric sums are merged exactly: the result has the same bits for any
    chunk size, and memory is bounded by one chunk. `on_chunk(result)` is called
    with every chunk's result, trajectories included (to stream them to a file);
    the returned results hold trajectories only with `keep_trajectories`.
    `progress(n)` is called with the run-steps done (runs x steps, over all chunks).
    backend: see simulate (chunks with trajectories run on numpy).
    """
    with_tr = keep_trajectories or on_chunk is not None
    if chunk_size is None:
        chunk_size = default_chunk_size(problem, with_tr)
    out = []
    for p, c in configs:
        # Merged as they come, so only one chunk's arrays are alive at a time.
        sums, indices, tr_parts, plan_s, run_s = None, [], [], 0.0, 0.0
        for chunk in run_chunks(runs, chunk_size):
            step = None if progress is None else (lambda n, size=len(chunk): progress(n * size))
            res = simulate(problem, p, c, np.asarray(chunk), keep_trajectories=with_tr, progress=step,
                           backend=backend)
            if on_chunk is not None:
                on_chunk(res)
            sums = res.sums if sums is None else sums.merge(res.sums)
            indices.append(res.run_indices)
            plan_s, run_s = plan_s + res.plan_seconds, run_s + res.run_seconds
            if keep_trajectories:
                tr_parts.append(res.trajectories)
        tr = concat_trajectories(tr_parts) if keep_trajectories else None
        out.append(SimResult(p, c, np.concatenate(indices), sums, plan_s, run_s, tr))
    return out


def summarize(result: SimResult, problem: Problem, threshold: float = 50.0) -> dict:
    """Headline figures of a Monte Carlo result (final values are at k = K)."""
    tab = result.sums.table(problem.dt)
    run_steps = result.runs * problem.steps
    return {
        "label": label(result.planner, result.criterion),
        "planner": result.planner,
        "criterion": result.criterion,
        "runs": result.runs,
        "final_rmse": float(tab["rmse"][-1]),
        "final_bound": float(tab["bound"][-1]),
        "final_anees": float(tab["anees"][-1]),
        "final_mean_sqrt_trace_p": float(tab["mean_sqrt_trace_p"][-1]),
        metrics.first_time_key(threshold): metrics.first_time_below(tab["rmse"], tab["t"], threshold),
        # None where the planning time was not measured (backend "numba")
        "plan_us_per_run_step": _finite_or_none(1e6 * result.plan_seconds / run_steps),
        "plan_ms_per_step": _finite_or_none(1e3 * result.plan_seconds / problem.steps),
        "run_time": result.run_seconds,
        "infeasible_run_steps": result.sums.infeasible,
        "estimator": problem.estimator,
        "rejected_run_steps": int(result.sums.rejected.sum()),
        "restarted_run_steps": result.sums.restarted,
    }


def _finite_or_none(x: float) -> float | None:
    return x if np.isfinite(x) else None
