"""The Gaussian-sum filter's compiled closed loop (foxhunt.sim.fastgsf, backend "numba") against the numpy path.

Metric sums over the same runs must agree to 1e-9 relative, as the EKF kernel's do
(tests/test_fastloop.py): the per-run numbers differ only by rounding (libm against numpy's
functions, the order of sums over a run's components, closed-form 2x2 solves and eigenvectors
against LAPACK). Covered: planner gradient with D, A and E, the search, three UAVs, runs handed
back to numpy where a constraint binds; a run's values do not depend on its batch (the first
update is shared by a batch's runs) nor on the thread count; what the kernel does not cover
(position errors modelled, a gate, another estimator) runs on numpy. Skipped only when numba
is not installed; the `test` extra installs it.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from foxhunt import scenario, sim
from foxhunt.planning import motion
from foxhunt.scenario_to_problem import problem_from_scenario
from foxhunt.sim import fastgsf, fastloop

pytest.importorskip("numba")


def problem(name="default", duration=40.0, **top):
    base: dict[str, Any] = scenario.load_scenario(name).model_dump()
    return problem_from_scenario(scenario.validate_scenario({**base, "duration": duration, **top}))


def assert_same_sums(a, b, rtol=1e-9):
    assert a.runs == b.runs and a.infeasible == b.infeasible
    for name in ("sq_error", "bound_tr", "nees", "sqrt_trace_p"):
        np.testing.assert_allclose(getattr(a, name), getattr(b, name), rtol=rtol, atol=0, err_msg=name)


CASES = {
    "default-gradient-D": ("default", "gradient", "D", {}),
    "default-gradient-A": ("default", "gradient", "A", {}),
    "default-gradient-E": ("default", "gradient", "E", {}),
    "default-search-D": ("default", "search", "D", {}),
    "three_uav-gradient-D": ("three_uav", "gradient", "D", {}),
    "three_uav-search-E": ("three_uav", "search", "E", {}),
    # process noise, an emitter above ground, a correlated prior, every constraint kind present, loose
    "q_altitude_constraints-gradient-A": (
        "default",
        "gradient",
        "A",
        dict(
            estimator={"method": "gsf", "process_noise": 4.0},
            emitter={"position": [6000.0, 8000.0], "altitude": 150.0},
            prior={"mean": [4000.0, 6000.0], "covariance": [[4e6, 1e6], [1e6, 9e6]]},
            constraints={
                "standoff": 500.0,
                "min_separation": 100.0,
                "max_separation": 1e5,
                "no_fly": [{"center": [-9000.0, 0.0], "radius": 100.0}],
                "area": [[-1e5, -1e5], [1e5, 1e5]],
            },
        ),
    ),
}


@pytest.mark.parametrize("case", list(CASES))
def test_compiled_gsf_sums_equal_numpy(case):
    name, planner, criterion, top = CASES[case]
    pr = problem(name, **top)
    assert pr.estimation.method == "gsf" and fastgsf.supports(pr, planner, criterion, False)
    runs = np.arange(2, 12)
    got = sim.simulate(pr, planner, criterion, runs, keep_trajectories=False, backend="numba")
    assert np.isnan(got.plan_seconds)  # the compiled path ran (it does not time the planning)
    want = sim.simulate(pr, planner, criterion, runs, keep_trajectories=False)
    assert_same_sums(got.sums, want.sums)
    _, failed = fastgsf.closed_loop(pr, planner, criterion, sim.standard_normals(pr, runs), motion.FEASIBILITY_TOL)
    assert not failed.any()  # all of it ran compiled


def test_runs_handed_back_to_numpy_give_the_same_sums():
    pr = problem(
        duration=120.0,
        constraints={
            "standoff": 1000.0,
            "no_fly": [{"center": [1000.0, 1500.0], "radius": 600.0}],
            "area": [[-3000.0, -1000.0], [12000.0, 12000.0]],
        },
    )
    runs = np.arange(8)
    _, failed = fastgsf.closed_loop(pr, "gradient", "D", sim.standard_normals(pr, runs), motion.FEASIBILITY_TOL)
    assert failed.any() and not failed.all()  # numpy's feasible-heading search was needed in some runs
    got = sim.simulate(pr, "gradient", "D", runs, keep_trajectories=False, backend="numba")
    want = sim.simulate(pr, "gradient", "D", runs, keep_trajectories=False)
    assert_same_sums(got.sums, want.sums)


def test_a_runs_values_do_not_depend_on_its_batch_or_the_thread_count():
    import numba

    pr = problem(duration=12.0)
    runs = np.arange(fastloop.PARALLEL_FROM + 10)  # the parallel kernel, its first update shared by all
    z = sim.standard_normals(pr, runs)
    before = numba.get_num_threads()
    try:
        numba.set_num_threads(1)
        one, _ = fastgsf.closed_loop(pr, "gradient", "D", z, motion.FEASIBILITY_TOL)
    finally:
        numba.set_num_threads(before)
    many, _ = fastgsf.closed_loop(pr, "gradient", "D", z, motion.FEASIBILITY_TOL)
    assert np.array_equal(one, many)
    alone, _ = fastgsf.closed_loop(pr, "gradient", "D", z[[17]], motion.FEASIBILITY_TOL)  # serial, alone
    assert np.array_equal(alone[..., 0], many[..., 17])


@pytest.mark.parametrize(
    "top",
    [
        {"uav": "position_std"},  # GNSS noise modelled: the kernel's UAVs report their true positions
        {"estimator": {"method": "gsf", "gate": 0.999}},
        {"estimator": {"method": "ekf"}},  # fastloop's, not this kernel's
    ],
)
def test_what_the_kernel_does_not_cover_runs_elsewhere(top):
    if top.get("uav") == "position_std":
        uavs = scenario.load_scenario("default").model_dump()["uav"]
        top = {"uav": [{**u, "position_std": 3.0} for u in uavs]}
    pr = problem(duration=12.0, **top)
    assert not fastgsf.supports(pr, "gradient", "D", False)
    got = sim.simulate(pr, "gradient", "D", [0, 1], keep_trajectories=False, backend="numba")
    want = sim.simulate(pr, "gradient", "D", [0, 1], keep_trajectories=False)
    assert_same_sums(got.sums, want.sums)
    gsf = problem(duration=12.0)
    for planner, keep in (("horizon", False), ("gradient", True)):
        assert not fastgsf.supports(gsf, planner, "D", keep)


def test_every_problem_field_is_classified_for_the_kernel():
    # fastloop's table is checked against the Problem (tests/test_fastloop.py); this one has its fields
    assert set(fastgsf.PROBLEM_FIELDS) == set(fastloop.PROBLEM_FIELDS)
    assert fastgsf.PROBLEM_FIELDS["estimation.method"].required == "gsf"
    assert fastgsf.PROBLEM_FIELDS["world.position_errors"].kind == fastloop.REFUSED


def test_draws_must_fit_the_inputs():
    pr = problem("three_uav", duration=10.0)
    inputs = fastgsf.gsf_inputs(pr, "gradient", "D", motion.FEASIBILITY_TOL)
    z = sim.standard_normals(pr, np.arange(3))
    for bad in (z[:, :-1], z[:, :, :2], z[0]):
        with pytest.raises(ValueError, match="std_normal"):
            fastgsf.run_kernel(inputs, bad)


def test_fastloop_is_the_file_the_kernel_cache_is_pinned_to():
    digest = fastgsf.fastloop_digest()
    assert digest == fastgsf.FASTLOOP_SHA256, (
        "foxhunt/sim/fastloop.py changed. numba's on-disk cache of the fastgsf kernels, which inline its "
        "functions, does not see edits of fastloop.py, so fastgsf compiles without the cache until the "
        f'pin is updated: set FASTLOOP_SHA256 = "{digest}" in foxhunt/sim/fastgsf.py.'
    )
