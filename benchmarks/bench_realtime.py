"""Real-time step latency: milliseconds per message of `foxhunt plan`'s engine.

Feeds the default scenario's simulated flight (with an [origin], so every answer also
converts to latitude/longitude) through plan_engine.handle_line, message by message, and
prints the median and the 95th percentile over the messages, the median of several
repeats; the same for PlanEngine.step alone on the messages' Observations (parsed
beforehand: what a non-JSON adapter pays); and, side by side, the same flight through
`simulate` (M = 1) per step. It also prints how closely the answers reproduce the run
(largest differences over all steps).

With --planner mission it prints the engine's start-up (the plan it makes from the scenario's
start before any message) and the first and slowest answers; --shift M moves every reported
position M metres east, so that the first observation is not the scenario's start (as in a
real flight: the start-up plan is then refined, not reused as it is).

    python benchmarks/bench_realtime.py [--repeats 5] [--planner mission] [--shift 150]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import statistics
import time

import numpy as np

from foxhunt import geodesy
from foxhunt.flight import plan_engine
from foxhunt.models.tdoa import slant_ranges
from foxhunt.planning import mission as mission_mod
from foxhunt.scenario import load_scenario
from foxhunt.scenario_to_problem import problem_from_scenario
from foxhunt.sim import Problem, simulate, toa_noise


def flight_messages(problem: Problem, tr) -> list[str]:
    noise = toa_noise(problem, [0])[0]
    lines = []
    for k in range(problem.steps + 1):
        msg = {
            "t": float(k * problem.dt),
            "uavs": [
                {
                    "id": i + 1,
                    "x": float(tr.positions[0, k, i, 0]),
                    "y": float(tr.positions[0, k, i, 1]),
                    "heading": math.degrees(tr.headings[0, k, i]),
                }
                for i in range(problem.n_uav)
            ],
        }
        if k:
            r = slant_ranges(
                problem.world.truth[None],
                tr.positions[0, k][None],
                problem.world.fleet.altitude,
                problem.world.emitter_altitude,
            )[0]
            msg["toa"] = (r / problem.world.model.c + noise[k - 1]).tolist()
        lines.append(json.dumps(msg))
    return lines


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--planner", default="gradient")
    ap.add_argument("--shift", type=float, default=0.0, help="[m] east, added to every reported position")
    args = ap.parse_args()
    if args.planner != "gradient" or args.shift:
        return startup(args)
    sc = load_scenario("default")
    problem = problem_from_scenario(sc)
    origin = geodesy.Origin(47.0, 8.0, 400.0)
    tr = simulate(problem, "gradient", "D", [0]).trajectories
    lines = flight_messages(problem, tr)
    obs = [
        plan_engine.parse_message(json.loads(line), problem.n_uav, problem.world.fleet.altitude, origin)
        for line in lines
    ]
    medians, p95s, step_medians, step_p95s, sims = [], [], [], [], []
    for _ in range(args.repeats):
        engine = plan_engine.PlanEngine(problem, "gradient", "D", origin)
        per, answers = [], []
        for n, line in enumerate(lines, start=1):
            t0 = time.perf_counter()
            answers.append(plan_engine.handle_line(engine, line, n))
            per.append(time.perf_counter() - t0)
        medians.append(1e3 * statistics.median(per))
        p95s.append(1e3 * float(np.percentile(per, 95)))
        engine, per = plan_engine.PlanEngine(problem, "gradient", "D", origin), []
        for o in obs:
            t0 = time.perf_counter()
            engine.step(o)
            per.append(time.perf_counter() - t0)
        step_medians.append(1e3 * statistics.median(per))
        step_p95s.append(1e3 * float(np.percentile(per, 95)))
        t0 = time.perf_counter()
        simulate(problem, "gradient", "D", [0])
        sims.append(1e3 * (time.perf_counter() - t0) / problem.steps)
    print(f"default scenario, gradient/D, {len(lines)} messages, median of {args.repeats} repeats")
    print(
        f"plan engine: {statistics.median(medians):.3f} ms/message median, {statistics.median(p95s):.3f} ms 95th percentile"
    )
    print(
        f"step alone: {statistics.median(step_medians):.3f} ms/observation median, "
        f"{statistics.median(step_p95s):.3f} ms 95th percentile"
    )
    print(f"simulate (M = 1): {statistics.median(sims):.3f} ms/step")
    a = [json.loads(x) for x in answers]
    est = np.array([[x["estimate"]["x"], x["estimate"]["y"]] for x in a])
    cov = np.array([x["covariance"] for x in a])
    wp = np.array([[[w["x"], w["y"]] for w in x["waypoints"]] for x in a[:-1]])
    hd = np.array([[w["heading"] for w in x["waypoints"]] for x in a[:-1]])
    cov_rel = np.abs(cov - tr.cov[0]).max(axis=(1, 2)) / np.abs(tr.cov[0]).max(axis=(1, 2))
    print(
        f"reproduction of the run: estimate {np.abs(est - tr.est[0]).max():.1e} m, covariance {cov_rel.max():.1e} "
        f"relative, waypoints {np.abs(wp - tr.positions[0, 1:]).max():.1e} m, "
        f"headings {np.abs(hd - np.degrees(tr.headings[0, 1:])).max():.1e} deg"
    )


def startup(args) -> None:
    """The engine's start-up and per-answer times for args.planner on a flight shifted args.shift m east."""
    problem = problem_from_scenario(load_scenario("default"))
    tr = simulate(problem, "gradient", "D", [0]).trajectories
    shifted = dataclasses.replace(tr, positions=tr.positions + np.array([args.shift, 0.0]))
    lines = flight_messages(problem, shifted)
    starts, firsts, later_max, later_med = [], [], [], []
    for _ in range(args.repeats):
        mission_mod._COLD_PLANS.clear()
        t0 = time.perf_counter()
        engine = plan_engine.PlanEngine(problem, args.planner, "D")
        starts.append(1e3 * (time.perf_counter() - t0))
        per = []
        for n, line in enumerate(lines, start=1):
            t0 = time.perf_counter()
            reply = plan_engine.handle_line(engine, line, n)
            per.append(1e3 * (time.perf_counter() - t0))
            assert not reply.startswith('{"error"'), reply
        firsts.append(per[0])
        later_max.append(max(per[1:]))
        later_med.append(statistics.median(per[1:]))
    print(
        f"default scenario, {args.planner}/D, {len(lines)} messages, positions shifted {args.shift:g} m east, "
        f"median of {args.repeats} repeats [ms]"
    )
    print(
        f"start-up (PlanEngine()): {statistics.median(starts):.1f}; first answer: {statistics.median(firsts):.1f}; "
        f"later answers: median {statistics.median(later_med):.1f}, slowest {statistics.median(later_max):.1f}"
    )


if __name__ == "__main__":
    main()
