"""Closed-loop throughput: run-steps per second of foxhunt's batched loop.

One run-step = plan + move + measure + EKF update + metrics for one run and one
step. Planner gradient, criterion D, the default scenario (K = 300 steps, two
UAVs, standoff and minimum separation active).

1. foxhunt batched at M = 1, 100, 10 000, 100 000 runs, each M in a fresh
   subprocess (so its peak RSS is its own), trajectories not kept (metrics
   stream); runs beyond --chunk are simulated chunk after chunk and their metric
   sums merged, so memory stays bounded at any M.
2. Side by side in this process, on the same runs and TOA noise:
   (a) a plain per-run Python loop on FilterPy's ExtendedKalmanFilter with the
       same gradient-D planner math (written out for one run),
   (b) foxhunt with M = 1 in a loop over the runs,
   (c) foxhunt batched over those runs,
   checks that all three give the same estimates at every step (to 1e-9
   relative), and prints the ratios against foxhunt batched at M = 10 000
   measured here (numpy, and numba when the extra `fast` is installed, whose
   per-run errors are checked against (c) too).

    python benchmarks/bench_closed_loop.py            # the full table (a few minutes)
    python benchmarks/bench_closed_loop.py --quick    # a fast check (M up to 10 000, one repeat)
"""

from __future__ import annotations

import argparse
import json
import math
import resource
import statistics
import subprocess
import sys
import time

import numpy as np

from foxhunt.planning import motion
from foxhunt.scenario import load_scenario
from foxhunt.scenario_to_problem import problem_from_scenario
from foxhunt.sim import Problem, fastloop, simulate, toa_noise
from foxhunt.sim.metrics import MetricSums

PLANNER, CRITERION = "gradient", "D"


def problem() -> Problem:
    # the paper's EKF: what the numba loop compiles and what the FilterPy loop reproduces
    return problem_from_scenario(load_scenario("default").with_overrides(estimator={"method": "ekf"}))


def peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # Linux: KiB


def run_batched(pr: Problem, runs, chunk: int, backend: str = "numpy") -> tuple[float, float, MetricSums]:
    """Wall and CPU seconds of the given runs (a count or indices) in chunks of at most `chunk` runs,
    and their merged metric sums."""
    idx = np.arange(runs) if np.ndim(runs) == 0 else np.asarray(runs)
    t0, c0 = time.perf_counter(), time.process_time()
    sums = MetricSums.zeros(pr.steps)
    for start in range(0, len(idx), chunk):
        res = simulate(pr, PLANNER, CRITERION, idx[start : start + chunk], keep_trajectories=False, backend=backend)
        sums = sums.merge(res.sums)
    return time.perf_counter() - t0, time.process_time() - c0, sums


def child(runs: int, repeats: int, chunk: int, backend: str) -> None:
    """One table row, run in a subprocess: prints JSON."""
    pr = problem()
    if backend == "numba":
        run_batched(pr, 1, chunk, backend)  # compile (or load the cache) before timing
    base = peak_rss_mb()
    times = [run_batched(pr, runs, chunk, backend)[:2] for _ in range(repeats)]
    print(
        json.dumps(
            {
                "runs": runs,
                "seconds": [t[0] for t in times],
                "cpu": [t[1] for t in times],
                "base_mb": base,
                "peak_mb": peak_rss_mb(),
            }
        )
    )


# --------------------------------------------------------------------------- the plain per-run reference


def reference_run(pr: Problem, noise: np.ndarray) -> tuple[np.ndarray, int]:
    """One run written plainly on FilterPy's EKF; noise (K, N) [s]. -> estimates (K+1, 2), unchecked steps.

    The steering is the clamp to the turn arc plus the feasibility check of the
    clamped waypoints (standoff around the estimate on the loiter circles,
    separations); the search for another heading is not written out here:
    steps where a clamped waypoint is infeasible are counted and returned (the
    comparison is only meaningful when that count is 0, which it is on the
    default scenario with gradient-D).
    """
    from filterpy.kalman import ExtendedKalmanFilter

    n, fl, cons = pr.n_uav, pr.world.fleet, pr.world.constraints
    dz2 = (fl.altitude - pr.world.emitter_altitude) ** 2
    r_mat, r_inv = pr.world.model.noise_cov(), np.linalg.inv(pr.world.model.noise_cov())
    truth = pr.world.truth

    def units(p, s):
        d = p - s
        rng = np.sqrt(np.sum(d * d, axis=1) + dz2)
        return d / rng[:, None], rng

    def hx(x, s):
        _, rng = units(x[:, 0], s)
        return (rng[0] - rng[1:])[:, None]

    def jac(x, s):
        u, _ = units(x[:, 0], s)
        return u[0] - u[1:]

    ekf = ExtendedKalmanFilter(dim_x=2, dim_z=n - 1)
    ekf.x = pr.estimation.prior_mean.reshape(2, 1).copy()
    ekf.P = pr.estimation.prior_cov.copy()
    ekf.R = r_mat
    ekf.Q = pr.estimation.transition.covar(pr.dt)
    s, psi = pr.world.positions0.copy(), pr.world.headings0.copy()
    info = np.linalg.inv(pr.estimation.prior_cov)
    est = [ekf.x[:, 0].copy()]
    unchecked = 0
    for k in range(1, pr.steps + 1):
        if ekf.Q.any():
            ekf.predict()  # F = I: P = P + Q
        p_hat, p = ekf.x[:, 0], ekf.P
        # planner: -d det(P+)/ds^i at the current positions
        u, rng = units(p_hat, s)
        h = u[0] - u[1:]
        ph = p @ h.T
        post = p - ph @ np.linalg.inv(h @ ph + r_mat) @ ph.T
        w = np.linalg.det(post) * post  # P+ (dJ/dP+) P+ with dJ/dP+ = det P+ P+^-1
        b = r_inv @ h @ w
        c = np.vstack([b.sum(axis=0), -b])
        target = psi.copy()
        for i in range(n):
            g = 2.0 * (np.eye(2) - np.outer(u[i], u[i])) @ c[i] / rng[i]
            desired = math.atan2(-g[1], -g[0]) if g.any() else psi[i]
            delta = max(-fl.max_turn[i], min(fl.max_turn[i], math.remainder(desired - psi[i], 2 * math.pi)))
            target[i] = math.remainder(psi[i] + delta, 2 * math.pi)
        wp = s + fl.step_length[:, None] * np.column_stack([np.cos(target), np.sin(target)])
        # feasibility of the clamped waypoints
        ok = True
        for i in range(n):
            if cons.standoff:
                best = -math.inf
                for side in (1.0, -1.0):
                    a = target[i] + side * fl.loiter_half_turn[i]
                    ctr = wp[i] + side * fl.loiter_radius[i] * np.array([-math.sin(a), math.cos(a)])
                    best = max(best, math.hypot(*(ctr - p_hat)) - (cons.standoff + fl.loiter_radius[i]))
                ok &= best >= -motion.FEASIBILITY_TOL
            for j in range(n):
                if j != i:
                    d = math.hypot(*(wp[i] - wp[j]))
                    if cons.min_separation is not None:
                        ok &= d - cons.min_separation >= -motion.FEASIBILITY_TOL
                    if cons.max_separation is not None:
                        ok &= cons.max_separation - d >= -motion.FEASIBILITY_TOL
        unchecked += not ok
        psi, s = target, wp
        # measure at the truth, update, metrics
        u_t, r_t = units(truth, s)
        z = (r_t[0] - r_t[1:]) + pr.world.model.c * (noise[k - 1, 0] - noise[k - 1, 1:])
        ekf.update(z[:, None], jac, hx, args=(s,), hx_args=(s,))
        h_t = u_t[0] - u_t[1:]
        info = info + h_t.T @ r_inv @ h_t
        e = ekf.x[:, 0] - truth
        _ = (e @ e, np.trace(np.linalg.inv(info)), e @ np.linalg.solve(ekf.P, e), math.sqrt(np.trace(ekf.P)))
        est.append(ekf.x[:, 0].copy())
    return np.array(est), unchecked


# --------------------------------------------------------------------------- main


def median_time(fn, repeats: int) -> float:
    out = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t0)
    return statistics.median(out)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="M up to 10 000, one repeat, 5 reference runs")
    ap.add_argument("--runs", type=int, nargs="+", help="the M of the table (default 1 100 10000 100000)")
    ap.add_argument("--repeats", type=int, help="repeats per M below 100 000 (median reported; default 3)")
    ap.add_argument("--reference-runs", type=int, help="runs of the side-by-side comparison (default 20)")
    ap.add_argument("--chunk", type=int, default=10_000, help="runs simulated at once (default 10000)")
    ap.add_argument(
        "--backend",
        nargs="+",
        choices=["numpy", "numba"],
        help="backends of the table (default both; numba only if installed)",
    )
    ap.add_argument("--child", type=int, help=argparse.SUPPRESS)
    args = ap.parse_args()
    repeats = args.repeats or (1 if args.quick else 3)
    if args.child is not None:
        child(args.child, repeats if args.child < 100_000 else 1, args.chunk, args.backend[0])
        return
    backends = args.backend or (["numpy", "numba"] if fastloop.available() else ["numpy"])
    runs_list = args.runs or ([1, 100, 10_000] if args.quick else [1, 100, 10_000, 100_000])
    n_ref = args.reference_runs or (5 if args.quick else 20)
    pr = problem()
    kk = pr.steps
    print(
        f"{PLANNER}-{CRITERION}, default scenario: K = {kk} steps, N = {pr.n_uav} UAVs, "
        f"numpy {np.__version__}, python {sys.version.split()[0]}"
    )
    print("one run-step = plan + move + measure + EKF update + metrics of one run; trajectories not kept\n")

    print(
        f"{'backend':>8} {'M':>8} {'repeats':>8} {'median s':>9} {'run-steps/s':>13} {'per CPU-s':>13} "
        f"{'peak RSS MB':>12} {'(at start)':>11}"
    )
    for backend in backends:
        for m in runs_list:
            cmd = [
                sys.executable,
                __file__,
                "--child",
                str(m),
                "--repeats",
                str(repeats),
                "--chunk",
                str(args.chunk),
                "--backend",
                backend,
            ]
            out = json.loads(subprocess.run(cmd, check=True, capture_output=True, text=True).stdout)
            sec, cpu = statistics.median(out["seconds"]), statistics.median(out["cpu"])
            print(
                f"{backend:>8} {m:>8} {len(out['seconds']):>8} {sec:>9.4f} {m * kk / sec:>13,.0f} "
                f"{m * kk / cpu:>13,.0f} {out['peak_mb']:>12.0f} {out['base_mb']:>11.0f}"
            )
    print(
        "(run-steps/s: wall clock; per CPU-s: per second of CPU time of the process, all threads;\n"
        " numba: compiled before timing; peak RSS includes the interpreter and imports, the value at start)"
    )

    # ---- side by side, this process
    ref_runs = np.arange(n_ref)
    noise = toa_noise(pr, ref_runs)
    print(f"\nside by side in this process, runs 0..{n_ref - 1} (median of {repeats}):")
    results = {}

    def plain():
        results["plain"] = [reference_run(pr, noise[j]) for j in range(n_ref)]

    def single():
        results["single"] = [simulate(pr, PLANNER, CRITERION, [m]).trajectories.est[0] for m in ref_runs]

    t_plain = median_time(plain, repeats)
    t_single = median_time(single, repeats)
    m_big = 10_000
    rs = {
        "(a) FilterPy EKF, plain per-run loop": n_ref * kk / t_plain,
        "(b) foxhunt, M = 1 in a loop": n_ref * kk / t_single,
    }
    for backend in backends:
        if backend == "numba":
            run_batched(pr, 1, args.chunk, backend)  # compile before timing
        t_big = median_time(lambda backend=backend: run_batched(pr, m_big, args.chunk, backend), repeats)
        rs[f"(c) foxhunt batched, M = {m_big:,}, {backend}"] = m_big * kk / t_big
    for name, v in rs.items():
        print(f"  {name:<48} {v:>13,.0f} run-steps/s")
    a, b = rs["(a) FilterPy EKF, plain per-run loop"], rs["(b) foxhunt, M = 1 in a loop"]
    for backend in backends:
        c = rs[f"(c) foxhunt batched, M = {m_big:,}, {backend}"]
        print(f"  ratios, {backend}: (c)/(a) = {c / a:,.0f}x, (c)/(b) = {c / b:,.0f}x")
    print(f"  (b)/(a) = {b / a:.2f}x")

    batched = simulate(pr, PLANNER, CRITERION, ref_runs).trajectories.est
    plain_est = np.array([e for e, _ in results["plain"]])
    unchecked = sum(u for _, u in results["plain"])
    single_est = np.array(results["single"])
    scale = np.max(np.abs(batched))

    def rel(x, y):
        return float(np.max(np.abs(x - y)) / scale)

    d_pa, d_pb, d_ab = rel(plain_est, batched), rel(single_est, batched), rel(plain_est, single_est)
    ok = max(d_pa, d_pb, d_ab) <= 1e-9 and unchecked == 0
    print(
        f"  same estimates at every step: max |difference| / max |estimate| = {d_pa:.1e} (a vs c), "
        f"{d_pb:.1e} (b vs c), {d_ab:.1e} (a vs b); tolerance 1e-9 -> {'OK' if ok else 'FAILED'}"
    )
    print(
        f"  (b vs c bit-identical: {np.array_equal(single_est, batched)}; "
        f"reference steps with an infeasible clamped waypoint: {unchecked})"
    )
    if "numba" in backends:
        # numba keeps no trajectories: compare each run's |e_k|^2 (the metric sums of a single run)
        want = np.sum((batched - pr.world.truth) ** 2, axis=-1)
        got = np.array(
            [
                simulate(pr, PLANNER, CRITERION, [m], keep_trajectories=False, backend="numba").sums.sq_error
                for m in ref_runs
            ]
        )
        d_sq = float(np.max(np.abs(np.sqrt(got) - np.sqrt(want))) / scale)
        ok &= d_sq <= 1e-9
        print(
            f"  numba vs (c): max ||e_k| difference| / max |estimate| = {d_sq:.1e} "
            f"(per run and step) -> {'OK' if d_sq <= 1e-9 else 'FAILED'}"
        )
    print(f"  peak RSS of this process: {peak_rss_mb():.0f} MB")
    if not ok:
        sys.exit(1)


if __name__ == "__main__":
    main()
