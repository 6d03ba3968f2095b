"""The closed-form fast paths (two UAVs: one range difference) against the general paths.

Each entry-by-entry 2x2 formula is checked against the general matmul/solve
code it replaces for N = 2, to 1e-12 relative, on random well-conditioned
inputs over a wide range of scales; and the cheap all-at-once feasibility
check of steer against the sequential search it short-cuts.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from foxhunt import linalg, scenario, sim
from foxhunt.estimators import kalman
from foxhunt.models import tdoa
from foxhunt.planning import motion
from foxhunt.scenario_to_problem import problem_from_scenario
from foxhunt.sim import metrics


def spd2(rng, batch, scale):
    a = rng.standard_normal((batch, 2, 2))
    p = scale * (a @ np.swapaxes(a, -1, -2) + 0.5 * np.eye(2))
    return 0.5 * (p + np.swapaxes(p, -1, -2))


def close(a, b, rtol=1e-12):
    scale = np.max(np.abs(b), axis=(-2, -1), keepdims=True) if b.ndim >= 2 else np.abs(b)
    assert np.all(np.abs(a - b) <= rtol * scale), np.max(np.abs(a - b) / scale)


@pytest.mark.parametrize("scale", [1e-2, 1.0, 1e6])
def test_joseph_closed_form_equals_matmul(scale):
    rng = np.random.default_rng(1)
    p = spd2(rng, 200, scale)
    h = rng.standard_normal((200, 1, 2))
    r = rng.uniform(0.1, 10.0, (200, 1, 1))
    k = rng.standard_normal((200, 2, 1)) * np.sqrt(scale)  # any gain, not only the optimal one
    fast = linalg._joseph_update_2x1(p, k, h, r)
    close(fast, linalg._joseph_update_matmul(p, k, h, r))
    assert np.array_equal(fast, linalg.joseph_update(p, k, h, r))  # the dispatch takes it
    np.testing.assert_array_equal(fast, np.swapaxes(fast, -1, -2))
    # a shared R (1, 1) broadcasts as in the general path
    close(linalg._joseph_update_2x1(p, k, h, r[0]), linalg._joseph_update_matmul(p, k, h, r[0]))


@pytest.mark.parametrize("scale", [1e-2, 1.0, 1e6])
def test_posterior_closed_form_equals_matmul(scale):
    rng = np.random.default_rng(2)
    p = spd2(rng, 200, scale)
    h = rng.standard_normal((200, 1, 2))
    r = np.array([[2.5]])
    fast = linalg._posterior_covariance_2x1(p, h, r)
    close(fast, linalg._posterior_covariance_matmul(p, h, r))
    assert np.array_equal(fast, linalg.posterior_covariance(p, h, r))
    # candidates on a grid: leading axes broadcast (M, G) against P (M, 1)
    hg = rng.standard_normal((200, 7, 1, 2))
    close(linalg.posterior_covariance(p[:, None], hg, r), linalg._posterior_covariance_matmul(p[:, None], hg, r))


def test_ekf_gain_closed_form_equals_solve():
    rng = np.random.default_rng(3)
    p = spd2(rng, 100, 1e4)
    h = rng.standard_normal((100, 1, 2))
    r = np.array([[18.0]])
    gain, s = kalman._gain_2x1(p, h, r)
    hp = h @ p
    s_ref = hp @ np.swapaxes(h, -1, -2) + r
    close(s, s_ref)
    close(gain, np.swapaxes(linalg.psd_solve(s_ref, hp), -1, -2))


def test_information_and_metric_closed_forms():
    rng = np.random.default_rng(4)
    info = spd2(rng, 100, 1e-3)
    h = rng.standard_normal((100, 1, 2))
    r_inv = np.array([[0.05]])
    close(metrics.information_step(info, h, r_inv), info + np.swapaxes(h, -1, -2) @ r_inv @ h)
    cov = spd2(rng, 100, 1e3)
    e = rng.standard_normal((100, 2)) * 30.0
    want_nees = np.einsum("mi,mij,mj->m", e, np.linalg.inv(cov), e)
    np.testing.assert_allclose(metrics.nees(e, cov, np.zeros(2)), want_nees, rtol=1e-11)
    np.testing.assert_allclose(metrics.bound_trace(info), np.trace(np.linalg.inv(info), axis1=1, axis2=2), rtol=1e-12)
    np.testing.assert_allclose(linalg.trace(cov), np.trace(cov, axis1=1, axis2=2), rtol=1e-15)
    np.testing.assert_allclose(metrics.squared_error(e, np.zeros(2)), np.sum(e * e, axis=1), rtol=1e-15)


def test_slant_ranges_entry_by_entry_equal_the_norm():
    rng = np.random.default_rng(5)
    p = rng.uniform(-1e4, 1e4, (50, 2))
    s = rng.uniform(-1e4, 1e4, (50, 3, 2))
    alt = np.array([1000.0, 700.0, 1200.0])
    d = p[:, None, :] - s
    want = np.sqrt(np.sum(d * d, axis=-1) + (alt - 20.0) ** 2)
    assert np.array_equal(tdoa.slant_ranges(p, s, alt, 20.0), want)  # same sums, same order


def test_wrap_angle_leaves_angles_in_range_bit_for_bit():
    a = np.random.default_rng(6).uniform(-np.pi, np.pi, 100_000)
    assert np.array_equal(linalg.wrap_angle(a), a)


SCENARIOS: dict[str, dict[str, Any]] = {
    # the default scenario's standoff and separation, made tight so that the search runs
    "tight": dict(constraints={"standoff": 1000.0, "min_separation": 1900.0, "max_separation": 2100.0}),
    "zones": dict(
        constraints={
            "standoff": 1000.0,
            "no_fly": [{"center": [1000.0, 1500.0], "radius": 600.0}],
            "area": [[-3000.0, -1000.0], [12000.0, 12000.0]],
        }
    ),
}


@pytest.mark.parametrize("name", list(SCENARIOS))
def test_steer_check_all_at_once_equals_the_sequential_search(name):
    base = scenario.load_scenario("default").model_dump()
    d = {**base, "duration": 120.0, **SCENARIOS[name]}
    pr = problem_from_scenario(scenario.validate_scenario(d))
    tr = sim.simulate(pr, "gradient", "D", range(6)).kept_trajectories()
    rng = np.random.default_rng(7)
    searched = 0
    for k in range(0, pr.steps, 5):  # states of real runs, desired headings at random
        s, psi, est = tr.positions[:, k], tr.headings[:, k], tr.est[:, k]
        desired = psi + rng.uniform(-1.0, 1.0, psi.shape)
        out, pos, bad = motion.steer_and_advance(desired, psi, s, est, pr.world.fleet, pr.world.constraints)
        target = motion.clamp_heading(desired, psi, pr.world.fleet.max_turn)
        ref_out, ref_bad = motion._steer_search(target, psi, s, est, pr.world.fleet, pr.world.constraints)
        assert np.array_equal(out, ref_out) and np.array_equal(bad, ref_bad)
        assert np.array_equal(pos, motion.advance(s, out, pr.world.fleet.step_length))
        searched += int(np.any(out != target))
    assert searched > 0  # the search was needed somewhere, so both branches ran


@pytest.mark.parametrize("seed", [0, 1, 12345, 2**32 + 1, 2**64 + 7, 2**130 + 5])
def test_standard_normals_equal_the_documented_streams_bit_for_bit(seed):
    base = scenario.load_scenario("default").model_dump()
    pr = problem_from_scenario(scenario.validate_scenario({**base, "duration": 7.0, "seed": seed}))
    runs = np.array([0, 1, 2, 1000, 77_777, 2**31, 2**32 - 1, 2**32, 2**33 + 5])  # the last two: 2-word spawn keys
    got = sim.standard_normals(pr, runs)
    for row, m in enumerate(runs):
        want = np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(int(m),))).standard_normal((7, 2))
        assert np.array_equal(got[row], want), m
        assert np.array_equal(got[row], sim.run_stream(seed, int(m)).standard_normal((7, 2)))
