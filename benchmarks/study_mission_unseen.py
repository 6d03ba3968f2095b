"""mission on random scenarios none of the studies has: its targets beyond the study's cells.

    python benchmarks/study_mission_unseen.py [--count 24] [--runs 8] [--seed 2026]

Draws `count` scenarios from a fixed seed (scenario i from numpy's default_rng([seed, i]), so
adding scenarios keeps the earlier ones; never tuned on): two or three UAVs (alternating) at
altitudes 200-2000 m, speeds 25-60 m/s, turn rates 3-15 deg/s, starting within 3 km of each
other with random headings; the emitter 3-15 km from the first UAV at a random bearing and at
0-300 m; a tilted prior, its largest std 1-5 km and the other 0.3-1 times that at a random
angle, its mean drawn from the prior itself (the truth is a draw from the prior); a standoff of
1000 m and a minimum separation of 300 m; 150-600 s at 1 s. Each scenario runs gradient, mission and
clairvoyant on runs 0..M-1 (common random numbers) with criterion D, A, E in turn and prints a Markdown table
with the targets: mission's final bound <= 1.5 x clairvoyant's, its t50 <= 1.1 x gradient's, no more
infeasible run-steps than gradient.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import time
from pathlib import Path

import numpy as np

from foxhunt.scenario import parse_scenario
from foxhunt.scenario_to_problem import problem_from_scenario
from foxhunt.sim import simulate, study_row
from foxhunt.sim.metrics import first_time_key
from foxhunt.sim.summary import RMSE_THRESHOLD

KEY = first_time_key(RMSE_THRESHOLD)
TARGET_BOUND, TARGET_T50 = 1.5, 1.1
CRITERIA = "DAE"  # scenario i's criterion: CRITERIA[i % 3]


def draw(seed: int, i: int) -> tuple[str, dict]:
    """Scenario i of `seed`: (TOML text, its drawn parameters)."""
    rng = np.random.default_rng([seed, i])
    n = 2 + i % 2
    alt = rng.uniform(200.0, 2000.0, n)
    speed = rng.uniform(25.0, 60.0, n)
    turn = rng.uniform(3.0, 15.0, n)
    heading = rng.uniform(0.0, 360.0, n)
    pos = np.zeros((n, 2))
    for j in range(1, n):  # each further UAV 0.5-3 km from the one before, in any direction
        a = rng.uniform(0.0, 2.0 * math.pi)
        pos[j] = pos[j - 1] + rng.uniform(500.0, 3000.0) * np.array([math.cos(a), math.sin(a)])
    dist, bearing = rng.uniform(3000.0, 15000.0), rng.uniform(0.0, 2.0 * math.pi)
    emitter = dist * np.array([math.cos(bearing), math.sin(bearing)])
    major = rng.uniform(1000.0, 5000.0)
    minor = major * rng.uniform(0.3, 1.0)
    tilt = rng.uniform(0.0, math.pi)
    rot = np.array([[math.cos(tilt), -math.sin(tilt)], [math.sin(tilt), math.cos(tilt)]])
    cov = rot @ np.diag([major**2, minor**2]) @ rot.T
    cov = 0.5 * (cov + cov.T)
    mean = emitter + np.linalg.cholesky(cov) @ rng.normal(size=2)
    duration = float(10 * round(rng.uniform(150.0, 600.0) / 10))
    e_alt = rng.uniform(0.0, 300.0)
    uavs = "".join(
        f"""
[[uav]]
position = [{pos[j, 0]:.1f}, {pos[j, 1]:.1f}]
altitude = {alt[j]:.1f}
heading = {heading[j]:.1f}
speed = {speed[j]:.2f}
max_turn_rate = {turn[j]:.2f}
"""
        for j in range(n)
    )
    text = f"""
name = "unseen{i:02d}"
duration = {duration}
dt = 1.0
seed = {1000 + i}
[emitter]
position = [{emitter[0]:.1f}, {emitter[1]:.1f}]
altitude = {e_alt:.1f}
[prior]
mean = [{mean[0]:.1f}, {mean[1]:.1f}]
covariance = [[{cov[0, 0]:.1f}, {cov[0, 1]:.1f}], [{cov[0, 1]:.1f}, {cov[1, 1]:.1f}]]
[measurement]
sigma_toa = 1e-8
{uavs}
[constraints]
standoff = 1000.0
min_separation = 300.0
"""
    params = {
        "uavs": n,
        "alt": [round(float(a)) for a in alt],
        "speed": [round(float(v)) for v in speed],
        "turn": [round(float(t), 1) for t in turn],
        "dist_km": round(dist / 1000.0, 1),
        "prior_km": (round(major / 1000.0, 1), round(minor / 1000.0, 1), round(math.degrees(tilt))),
        "duration": duration,
    }
    return text, params


def row_of(problem, planner: str, crit: str, runs: int) -> dict:
    res = simulate(problem, planner, crit, range(runs))
    res.planner = planner
    return study_row(res, problem, RMSE_THRESHOLD)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--count", type=int, default=24)
    ap.add_argument("--runs", type=int, default=8)
    ap.add_argument("--seed", type=int, default=2026)
    ap.add_argument("--only", help="comma-separated scenario indices (default: all)")
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()
    t_start = time.perf_counter()
    idx = [int(v) for v in args.only.split(",")] if args.only else range(args.count)
    print(
        f"# {len(idx)} scenarios of seed {args.seed}, M = {args.runs} runs each; load average {os.getloadavg()}",
        flush=True,
    )
    head = (
        "| scenario | criterion | UAVs | altitudes [m] | speeds [m/s] | turn [deg/s] | emitter [km] | prior std [km] (tilt) "
        "| duration [s] | clairvoyant bound [m] | mission bound [m] | mission / clairvoyant "
        "| t50 mission [s] | t50 gradient [s] | mission / gradient | infeasible mission / gradient "
        "| mission plan [µs/run-step] |"
    )
    print(head)
    print("|" + "|".join([":---"] + ["---:"] * (head.count("|") - 2)) + "|", flush=True)
    out = []
    for i in idx:
        text, par = draw(args.seed, i)
        pb = problem_from_scenario(parse_scenario(text, f"unseen scenario {i}"))
        crit = CRITERIA[i % len(CRITERIA)]
        rows = {p: row_of(pb, p, crit, args.runs) for p in ("gradient", "mission", "clairvoyant")}
        b_ratio = rows["mission"]["final_bound"] / rows["clairvoyant"]["final_bound"]
        tm, tg = rows["mission"][KEY], rows["gradient"][KEY]
        t_ratio = None if tm is None or tg is None else tm / tg
        t_pass = (tm is not None and tg is not None and t_ratio is not None and t_ratio <= TARGET_T50) or tg is None
        inf_m, inf_g = rows["mission"]["infeasible_run_steps"], rows["gradient"]["infeasible_run_steps"]
        rec = {
            "i": i,
            **par,
            **{
                p: {k: r[k] for k in ("final_bound", KEY, "infeasible_run_steps", "plan_us_per_run_step")}
                for p, r in rows.items()
            },
        }
        rec.update(bound_ratio=b_ratio, t50_ratio=t_ratio, bound_pass=b_ratio <= TARGET_BOUND, t50_pass=t_pass)
        out.append(rec)
        lo, hi, tilt = par["prior_km"]
        print(
            f"| unseen{i:02d} | {crit} | {par['uavs']} | {' / '.join(map(str, par['alt']))} | {' / '.join(map(str, par['speed']))} "
            f"| {' / '.join(map(str, par['turn']))} | {par['dist_km']} | {lo} x {hi} ({tilt} deg) | {par['duration']:.0f} "
            f"| {rows['clairvoyant']['final_bound']:.4g} | {rows['mission']['final_bound']:.4g} "
            f"| {b_ratio:.2f} {'pass' if b_ratio <= TARGET_BOUND else 'FAIL'} "
            f"| {tm if tm is not None else '-'} | {tg if tg is not None else '-'} "
            f"| {'-' if t_ratio is None else f'{t_ratio:.2f}'} {'pass' if t_pass else 'FAIL'} "
            f"| {inf_m} / {inf_g} {'pass' if inf_m <= inf_g else 'FAIL'} "
            f"| {rows['mission']['plan_us_per_run_step']:.0f} |",
            flush=True,
        )
    nb = sum(r["bound_pass"] for r in out)
    nt = sum(r["t50_pass"] for r in out)
    print(
        f"\nfinal bound <= {TARGET_BOUND} x clairvoyant's: {nb} of {len(out)}; t50 <= {TARGET_T50} x gradient's: "
        f"{nt} of {len(out)}; {time.perf_counter() - t_start:.0f} s, load average {os.getloadavg()}"
    )
    if args.json:
        args.json.write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
