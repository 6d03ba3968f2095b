"""The numba closed loop (foxhunt.fastloop, backend="numba") against the numpy path.

Metric sums over the same runs must agree to 1e-9 relative (the per-run numbers
differ only by the rounding of libm against numpy's sin/cos/atan2, and the
order of the sums over runs). Per run, on an asymmetric problem in variants
where each constraint binds, the compiled values agree with numpy's to 1e-9 step
by step until the step where numpy needed its feasible-heading search, where the
compiled loop must hand the run back; swapping any two same-typed fields of the
kernel's inputs breaks that or the check of its constraint margins. Every
Problem field must be classified in fastloop.PROBLEM_FIELDS. Skipped only when
numba is not installed; the `test` extra installs it.
"""

from __future__ import annotations

import dataclasses
import functools
import itertools
import types
import typing
from typing import Any

import numpy as np
import pytest

from foxhunt import estimators, scenario, sim
from foxhunt.models.transition import RandomWalk
from foxhunt.planning import motion, planners
from foxhunt.scenario_to_problem import problem_from_scenario
from foxhunt.sim import fastloop, metrics

pytest.importorskip("numba")

BASE: dict[str, Any] = scenario.load_scenario("default").model_dump()


def problem(duration=60.0, **top):
    return problem_from_scenario(scenario.validate_scenario({**BASE, "duration": duration, **top}))


def assert_same_sums(a, b, rtol=1e-9):
    assert a.runs == b.runs and a.infeasible == b.infeasible
    for name in ("sq_error", "bound_tr", "nees", "sqrt_trace_p"):
        x, y = getattr(a, name), getattr(b, name)
        np.testing.assert_allclose(x, y, rtol=rtol, atol=0, err_msg=name)


CASES = {
    "default": {},
    # process noise, an emitter above ground, another prior covariance
    "q_and_altitude": dict(
        estimator={"method": "ekf", "process_noise": 4.0},
        emitter={"position": [6000.0, 8000.0], "altitude": 150.0},
        prior={"mean": [4000.0, 6000.0], "covariance": [[4e6, 1e6], [1e6, 9e6]]},
    ),
    # every kind of constraint present but never binding: the check code runs, no hand-back
    "all_constraints_loose": dict(
        constraints={
            "standoff": 500.0,
            "min_separation": 100.0,
            "max_separation": 1e5,
            "no_fly": [{"center": [-9000.0, 0.0], "radius": 100.0}],
            "area": [[-1e5, -1e5], [1e5, 1e5]],
        }
    ),
}


@pytest.mark.parametrize("case", list(CASES))
@pytest.mark.parametrize("criterion", ["D", "A", "E"])
def test_numba_sums_equal_numpy(case, criterion):
    pr = problem(**CASES[case])
    runs = np.arange(3, 15)
    got = sim.simulate(pr, "gradient", criterion, runs, keep_trajectories=False, backend="numba")
    want = sim.simulate(pr, "gradient", criterion, runs, keep_trajectories=False)
    assert_same_sums(got.sums, want.sums)
    _, failed = fastloop.closed_loop(pr, criterion, sim.standard_normals(pr, runs), motion.FEASIBILITY_TOL)
    assert not failed.any()  # all of it ran compiled


@pytest.mark.parametrize(
    "constraints",
    [
        {"standoff": 1000.0, "min_separation": 1900.0, "max_separation": 2100.0},
        {
            "standoff": 1000.0,
            "no_fly": [{"center": [1000.0, 1500.0], "radius": 600.0}],
            "area": [[-3000.0, -1000.0], [12000.0, 12000.0]],
        },
    ],
)
def test_runs_handed_back_to_numpy_give_the_same_sums(constraints):
    pr = problem(duration=120.0, constraints=constraints)
    runs = np.arange(10)
    _, failed = fastloop.closed_loop(pr, "D", sim.standard_normals(pr, runs), motion.FEASIBILITY_TOL)
    assert failed.any()  # the search was needed, so those runs went to numpy
    got = sim.simulate(pr, "gradient", "D", runs, keep_trajectories=False, backend="numba")
    want = sim.simulate(pr, "gradient", "D", runs, keep_trajectories=False)
    assert_same_sums(got.sums, want.sums)


def test_per_run_values_do_not_depend_on_the_thread_count_or_the_batch():
    import numba

    pr = problem(duration=20.0)
    runs = np.arange(fastloop.PARALLEL_FROM + 10)  # the parallel kernel
    z = sim.standard_normals(pr, runs)
    before = numba.get_num_threads()
    try:
        numba.set_num_threads(1)
        one, _ = fastloop.closed_loop(pr, "D", z, motion.FEASIBILITY_TOL)
    finally:
        numba.set_num_threads(before)
    many, _ = fastloop.closed_loop(pr, "D", z, motion.FEASIBILITY_TOL)
    assert np.array_equal(one, many)
    alone, _ = fastloop.closed_loop(pr, "D", z[[17]], motion.FEASIBILITY_TOL)  # the serial kernel
    assert np.array_equal(alone[..., 0], many[..., 17])  # run 17 alone = run 17 in the batch


def test_sums_from_values_equal_add():
    pr = problem(duration=20.0)
    tr = sim.simulate(pr, "gradient", "D", range(7)).kept_trajectories()
    from foxhunt.sim import metrics

    truth = np.broadcast_to(pr.world.truth, (7, 2))
    info = np.linalg.inv(tr.cov[:, 0])  # any SPD stand-in for J
    want = metrics.MetricSums.zeros(pr.steps, runs=7)
    values = np.empty((4, pr.steps + 1, 7))
    for k in range(pr.steps + 1):
        want.add(k, tr.est[:, k], tr.cov[:, k], truth, info)
        values[:, k] = [
            metrics.squared_error(tr.est[:, k], truth),
            metrics.bound_trace(info),
            metrics.nees(tr.est[:, k], tr.cov[:, k], truth),
            np.sqrt(np.trace(tr.cov[:, k], axis1=1, axis2=2)),
        ]
    got = metrics.MetricSums.from_values(values)
    assert got.runs == want.runs
    for name in ("sq_error", "bound_tr", "nees", "sqrt_trace_p"):
        assert np.array_equal(getattr(got, name), getattr(want, name)), name


def test_unsupported_configurations_run_on_numpy():
    pr = problem(duration=20.0)
    for planner, criterion, keep in (("orbit", "D", False), ("gradient", "D", True)):
        got = sim.simulate(pr, planner, criterion, [0, 1], keep_trajectories=keep, backend="numba")
        want = sim.simulate(pr, planner, criterion, [0, 1], keep_trajectories=keep)
        assert np.array_equal(got.sums.sq_error, want.sums.sq_error)
    for estimator in ({"method": "ukf"}, {"method": "ekf", "gate": 0.999}):  # not the plain EKF
        pr_e = problem(duration=20.0, estimator=estimator)
        got = sim.simulate(pr_e, "gradient", "D", [0, 1], keep_trajectories=False, backend="numba")
        want = sim.simulate(pr_e, "gradient", "D", [0, 1], keep_trajectories=False)
        assert np.array_equal(got.sums.sq_error, want.sums.sq_error) and np.isfinite(got.plan_seconds)
    with pytest.raises(ValueError, match="backend"):
        sim.simulate(pr, "gradient", "D", [0], backend="cuda")


@pytest.mark.slow
def test_cli_backend_numba_metrics_match_numpy(tmp_path, capsys, monkeypatch):
    import csv

    from foxhunt.apps.cli import main

    for backend in ("numpy", "numba"):
        assert (
            main(
                [
                    "montecarlo",
                    "default",
                    "--runs",
                    "6",
                    "--out",
                    str(tmp_path / backend),
                    "--backend",
                    backend,
                    "--no-progress",
                ]
            )
            == 0
        )
    capsys.readouterr()
    rows = {
        b: list(csv.DictReader((tmp_path / b / "gradient-D" / "metrics.csv").read_text().splitlines()))
        for b in ("numpy", "numba")
    }
    for col in ("rmse", "bound", "anees", "mean_sqrt_trace_p"):
        a = np.array([float(r[col]) for r in rows["numpy"]])
        b = np.array([float(r[col]) for r in rows["numba"]])
        np.testing.assert_allclose(b, a, rtol=1e-9, err_msg=col)
    # without numba: one line, exit code 2
    monkeypatch.setattr(fastloop, "available", lambda: False)
    assert main(["montecarlo", "default", "--runs", "2", "--out", str(tmp_path / "x"), "--backend", "numba"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "foxhunt[fast]" in err


def test_slices_of_runs_give_the_same_sums(monkeypatch):
    pr = problem(duration=30.0)
    runs = np.arange(23)
    whole = sim.simulate(pr, "gradient", "D", runs, keep_trajectories=False, backend="numba")
    monkeypatch.setattr(sim.loop, "NUMBA_SLICE", 5)
    sliced = sim.simulate(pr, "gradient", "D", runs, keep_trajectories=False, backend="numba")
    assert_same_sums(sliced.sums, whole.sums, rtol=0)  # exact sums: the same bits


def test_compiled_binning_gives_the_exact_sums_of_from_values():
    from foxhunt.sim import metrics

    pr = problem(duration=20.0)
    real, _ = fastloop.closed_loop(pr, "D", sim.standard_normals(pr, np.arange(40)), motion.FEASIBILITY_TOL)
    rng = np.random.default_rng(3)
    wide = rng.standard_normal((4, 5, 300)) * 10.0 ** rng.uniform(-300, 300, (4, 5, 300))  # signs, exponents
    wide[0, 0, :7] = 0.0
    wide[1, 2, :3] = 5e-324  # subnormal
    for values in (real, wide):
        want = metrics.MetricSums.from_values(values)
        got = metrics.MetricSums.zeros(values.shape[1] - 1, runs=values.shape[-1])
        fastloop.add_values_to(got, values)
        assert got.exact.exact == want.exact.exact  # the same integers
    zero = metrics.MetricSums.zeros(2, runs=3)
    assert fastloop.add_values_to(zero, np.zeros((4, 3, 3)))
    assert zero.exact.exact == metrics.MetricSums.zeros(2).exact.exact
    bad = real.copy()
    bad[2, 3, 5] = np.inf  # left to ExactSums.add
    untouched = metrics.MetricSums.zeros(real.shape[1] - 1)
    assert not fastloop.add_values_to(untouched, bad)
    assert untouched.exact.exact == metrics.MetricSums.zeros(real.shape[1] - 1).exact.exact


# ------------------------------------------------------------------ which Problem fields the kernel uses


def dataclass_leaf_paths(cls: type, prefix: str = "") -> list[str]:
    """Dotted paths of the fields of dataclass cls, nested dataclasses (also in a union, e.g.
    `Params | None`) replaced by their own fields."""
    hints = typing.get_type_hints(cls)
    out = []
    for f in dataclasses.fields(cls):
        if not f.init:
            continue  # derived in __post_init__ (e.g. TdoaModel's R) from the fields listed
        hint = hints[f.name]
        members = typing.get_args(hint) if typing.get_origin(hint) in (typing.Union, types.UnionType) else (hint,)
        nested = [t for t in members if isinstance(t, type) and dataclasses.is_dataclass(t)]
        if nested:
            for t in nested:
                out += [p for p in dataclass_leaf_paths(t, f"{prefix}{f.name}.") if p not in out]
        else:
            out.append(prefix + f.name)
    return out


def test_every_problem_field_is_classified_for_the_kernel():
    fields = dataclass_leaf_paths(sim.Problem)
    assert "world.fleet.speed" in fields and "world.model.sigma_toa" in fields  # the recursion works
    missing = [p for p in fields if p not in fastloop.PROBLEM_FIELDS]
    assert not missing, (
        f"Problem field(s) {missing} are not in fastloop.PROBLEM_FIELDS. Decide for each what the compiled "
        "loop does with it and add it to the table: READ (kernel_inputs passes it to the kernel), REFUSED "
        "with the one value the kernel implements (supports() is False for any other, so simulate runs "
        "numpy), or IRRELEVANT (say why nothing the kernel supports depends on it)."
    )
    stale = [p for p in fastloop.PROBLEM_FIELDS if p not in fields]
    assert not stale, f"fastloop.PROBLEM_FIELDS names {stale}, which are no Problem fields (any more): remove them"
    assert {u.kind for u in fastloop.PROBLEM_FIELDS.values()} <= {fastloop.READ, fastloop.REFUSED, fastloop.IRRELEVANT}


def _other(value):
    """Another value of the same kind (the perturbation below)."""
    if value is None:
        return 0.5
    if isinstance(value, (bool, np.bool_)):
        return not value
    if isinstance(value, (int, np.integer)):
        return value + 1
    if isinstance(value, (float, np.floating)):
        return 1.5 * value + 1.0
    if isinstance(value, np.ndarray):
        return 1.25 * value + 1.0
    if isinstance(value, str):
        return value + "_other"
    if isinstance(value, RandomWalk):
        return RandomWalk(1.5 * value.diffusion + 1.0, value.ndim)
    if isinstance(value, estimators.EstimatorParams):
        return estimators.PfParams(particles=123)  # another estimator's parameters
    raise TypeError(f"test_field_classification_is_honest: no other value for {type(value)}; add one to _other")


def _replaced(obj, path: str, value):
    """obj (a frozen dataclass) with the field at dotted path replaced."""
    head, _, rest = path.partition(".")
    return dataclasses.replace(obj, **{head: _replaced(getattr(obj, head), rest, value) if rest else value})


def _leaves(inputs) -> list[np.ndarray]:
    return [np.asarray(v) for part in inputs for v in part]


def test_field_classification_is_honest():
    """Changing a READ field changes the kernel inputs; an IRRELEVANT one changes neither them nor
    supports(); a REFUSED one makes supports() False."""
    pr = asym_problem()  # every field set, no constraint off
    base = _leaves(fastloop.kernel_inputs(pr, "E", motion.FEASIBILITY_TOL))
    assert fastloop.supports(pr, "gradient", "E", False)
    for path, use in fastloop.PROBLEM_FIELDS.items():
        other = _replaced(pr, path, _other(fastloop.field_value(pr, path)))
        if use.kind == fastloop.REFUSED:
            assert not fastloop.supports(other, "gradient", "E", False), path
            continue
        assert fastloop.supports(other, "gradient", "E", False), path
        same = all(
            np.array_equal(a, b)
            for a, b in zip(base, _leaves(fastloop.kernel_inputs(other, "E", motion.FEASIBILITY_TOL)))
        )
        assert same == (use.kind == fastloop.IRRELEVANT), f"{path} is {use.kind}, but the kernel inputs " + (
            "do not depend on it" if same else "change with it"
        )


# ------------------------------------------------------------------ the kernel against numpy, field by field
# An asymmetric problem (every field distinct: two UAVs with different speeds, turn rates,
# altitudes, headings; an emitter altitude, process noise, a correlated prior, dt = 2 s; every
# constraint on) in variants where different constraints bind, for different runs at different
# steps. The compiled runs must equal numpy's step by step until the step where numpy needed
# its feasible-heading search, and be handed back exactly there (NaN from there on). The
# kernel's margin functions must equal motion's on waypoints all over the constraints. Then
# every swap of two same-typed fields of KernelInputs (or of two entries of one) breaks one of
# these checks (test_swapped_kernel_inputs_are_caught).

ASYM: dict[str, Any] = {
    "duration": 100.0,
    "dt": 2.0,
    "emitter": {"position": [6000.0, 8000.0], "altitude": 150.0},
    "prior": {"mean": [4000.0, 6500.0], "covariance": [[4e6, 1e6], [1e6, 9e6]]},
    "estimator": {"method": "ekf", "process_noise": 2.0},  # m^2/s: 4 m^2 per step of 2 s
    "measurement": {"sigma_toa": 2e-8},
    "uav": [
        {"position": [4000.0, 3000.0], "altitude": 1000.0, "heading": 90.0, "speed": 40.0, "max_turn_rate": 6.0},
        {"position": [2500.0, -300.0], "altitude": 700.0, "heading": 60.0, "speed": 55.0, "max_turn_rate": 4.0},
    ],
    "constraints": {
        "standoff": 1000.0,
        "min_separation": 400.0,
        "max_separation": 12000.0,
        "no_fly": [{"center": [-3000.0, 1500.0], "radius": 500.0}, {"center": [-4000.0, 9000.0], "radius": 700.0}],
        "area": [[-8000.0, -6000.0], [15000.0, 16000.0]],
    },
}


def asym_problem(constraints=None, uav=None, **top):
    cfg = {**BASE, **ASYM, **top}
    cfg["constraints"] = {**ASYM["constraints"], **(constraints or {})}
    if uav is not None:
        cfg["uav"] = [{**u, **o} for u, o in zip(ASYM["uav"], uav)]
    return problem_from_scenario(scenario.validate_scenario(cfg))


# name: (criterion, asym_problem arguments); each binds the constraint it is named after
VARIANTS: dict[str, tuple[str, dict[str, Any]]] = {
    "standoff": ("E", {}),
    "min_separation": ("D", {"constraints": {"standoff": 100.0, "min_separation": 3000.0}}),
    "max_separation": ("A", {"constraints": {"standoff": 100.0, "max_separation": 5000.0}}),
    "no_fly": (
        "D",
        {
            "constraints": {
                "standoff": 100.0,
                "no_fly": [
                    {"center": [5350.0, 5420.0], "radius": 500.0},
                    {"center": [3390.0, 1650.0], "radius": 400.0},
                ],
            }
        },
    ),
    "area": ("E", {"constraints": {"standoff": 100.0, "area": [[810.0, -6000.0], [5340.0, 5820.0]]}}),
    "full_turn": ("A", {"uav": [{}, {"max_turn_rate": 120.0}]}),  # UAV 2 turns any way in one step
}
RUNS = np.arange(24)


def numpy_reference(pr, criterion, runs):
    """The numpy path's per-run metric values (4, K+1, M) and, per run, the first step whose
    clamped desired waypoints violate a constraint (where the compiled loop hands it back),
    K + 1 if none."""
    tr = sim.simulate(pr, "gradient", criterion, runs).kept_trajectories()
    truth = np.broadcast_to(pr.world.truth, (len(runs), 2))
    values = np.stack(
        [
            np.stack(
                [
                    metrics.squared_error(tr.est[:, k], truth),
                    tr.bound[:, k] ** 2,
                    metrics.nees(tr.est[:, k], tr.cov[:, k], truth),
                    np.sqrt(tr.cov[:, k, 0, 0] + tr.cov[:, k, 1, 1]),
                ]
            )
            for k in range(pr.steps + 1)
        ],
        axis=1,
    )
    ctx = sim.plan_context(pr, criterion, tr.headings[:, 0])
    first = np.full(len(runs), pr.steps + 1)
    for k in range(pr.steps, 0, -1):
        prior = planners.PlanState(
            k,
            tr.est[:, k - 1],
            estimators.ekf_predict(tr.cov[:, k - 1], pr.estimation.transition.covar(pr.dt)),
            tr.positions[:, k - 1],
            tr.headings[:, k - 1],
        )
        target = motion.clamp_heading(planners.gradient(prior, ctx), prior.headings, pr.world.fleet.max_turn)
        cos_t, sin_t = np.cos(target), np.sin(target)
        wp = motion._advance_cs(prior.positions, cos_t, sin_t, pr.world.fleet.step_length)
        ok = np.all(
            motion._all_margins(wp, cos_t, sin_t, prior.estimate, pr.world.fleet, pr.world.constraints)
            >= -motion.FEASIBILITY_TOL,
            axis=-1,
        )
        first[~ok] = k
    return values, first


@functools.cache
def references():
    """Per variant: (criterion, problem, the standard normals, numpy_reference)."""
    out = {}
    for name, (criterion, kw) in VARIANTS.items():
        pr = asym_problem(**kw)
        out[name] = criterion, pr, sim.standard_normals(pr, RUNS), numpy_reference(pr, criterion, RUNS)
    return out


def loop_mismatches(name, inputs) -> str | None:
    """What differs between the compiled runs on `inputs` and numpy's for variant `name`, or None."""
    _, pr, z, (want, first) = references()[name]
    try:
        got, failed = fastloop.run_kernel(inputs, z)
    except (ValueError, ArithmeticError) as exc:  # e.g. a step count that does not fit the draws
        return f"{name}: {type(exc).__name__}: {exc}"
    handed_back_at = np.where(np.isnan(got[0]).any(axis=0), np.argmax(np.isnan(got[0]), axis=0), pr.steps + 1)
    if not (np.array_equal(handed_back_at, first) and np.array_equal(failed, first <= pr.steps)):
        return f"{name}: handed back at {handed_back_at}, numpy searched first at {first}"
    for m in range(len(RUNS)):
        a, b = got[:, : first[m], m], want[:, : first[m], m]
        if not np.allclose(a, b, rtol=1e-9, atol=0.0):
            return f"{name}: run {m} differs, max rel {np.max(np.abs(a - b) / np.abs(b)):.2e}"
    return None


def test_compiled_runs_equal_numpy_until_the_step_handed_back():
    for name in VARIANTS:
        criterion, pr, _, (_, first) = references()[name]
        assert 0 < np.sum(first <= pr.steps) < len(RUNS), name  # some runs handed back, some not
        inputs = fastloop.kernel_inputs(pr, criterion, motion.FEASIBILITY_TOL)
        assert loop_mismatches(name, inputs) is None


@functools.cache
def margin_samples():
    """Waypoints of both UAVs (S, 2, 2) [m] with headings (S, 2) [rad] and estimates (S, 2) [m], near the
    estimate, the no-fly circles and the area walls of asym_problem() and at separations around both
    bounds, and motion's zone margins (S, 2) and pair margins (S,) there."""
    pr = asym_problem()
    cons, fl = pr.world.constraints, pr.world.fleet
    rng = np.random.default_rng(5)
    (x0, y0), (x1, y1) = cons.area
    anchors = np.array([*cons.no_fly_centers, [x0, 0.0], [x1, 5000.0], [2000.0, y0], [3000.0, y1], [4000.0, 6500.0]])
    s = 600
    est = np.array([4000.0, 6500.0]) + rng.normal(0.0, 1500.0, (s, 2))
    first = np.where(rng.random((s, 1)) < 0.3, est, anchors[rng.integers(len(anchors), size=s)])
    first = first + rng.normal(0.0, 900.0, (s, 2))
    sep = rng.uniform(0.0, 14000.0, s)[:, None] * np.stack([np.cos(a := rng.uniform(0, 2 * np.pi, s)), np.sin(a)], -1)
    pos = np.stack([first, first + sep], axis=1)
    heading = rng.uniform(-np.pi, np.pi, (s, 2))
    zone = np.stack(
        [
            motion.zone_margin(pos[:, i], heading[:, i], fl.loiter_radius[i], est, cons, fl.loiter_half_turn[i])
            for i in range(2)
        ],
        axis=-1,
    )
    pair = motion.pair_margin(pos[:, 0], pos[:, 1, None, :], cons)
    return pos, heading, est, zone, pair


def kernel_margins(inputs, pos, heading, est):
    """The compiled zone margins (S, 2) and pair margins (S,) [m] of fastloop on `inputs`."""
    fastloop._compile()
    fl, cons = inputs.fleet, inputs.constraints
    zone = np.array(
        [
            [
                fastloop._zone_margin(
                    px=p[i, 0],
                    py=p[i, 1],
                    cos_h=np.cos(h[i]),
                    sin_h=np.sin(h[i]),
                    rad=fl.loiter_radius[i],
                    sin_d=fl.sin_half[i],
                    cos_d=fl.cos_half[i],
                    ex=e[0],
                    ey=e[1],
                    standoff=cons.standoff,
                    nf_c=cons.no_fly_centers,
                    nf_r=cons.no_fly_radii,
                    area=cons.area,
                )
                for i in range(2)
            ]
            for p, h, e in zip(pos, heading, est)
        ]
    )
    pair = np.array(
        [
            fastloop._pair_margin(
                p[0, 0], p[0, 1], p[1, 0], p[1, 1], min_sep=cons.min_separation, max_sep=cons.max_separation
            )
            for p in pos
        ]
    )
    return zone, pair


def margin_mismatches(inputs) -> str | None:
    pos, heading, est, zone, pair = margin_samples()
    got_zone, got_pair = kernel_margins(inputs, pos, heading, est)
    for name, got, want in (("zone", got_zone, zone), ("pair", got_pair, pair)):
        if not np.allclose(got, want, rtol=1e-12, atol=1e-9):
            return f"{name} margins differ by up to {np.max(np.abs(got - want)):.3g} m"
    return None


def test_kernel_margins_equal_motion():
    pos, _, est, zone, pair = margin_samples()
    # every constraint is the tightest one for some samples
    pr = asym_problem()
    for off in (
        {"standoff": None},
        {"no_fly": [ASYM["constraints"]["no_fly"][1]]},
        {"no_fly": [ASYM["constraints"]["no_fly"][0]]},
        {"area": None},
    ):
        cons = asym_problem(constraints=off).world.constraints
        _, heading, *_ = margin_samples()
        m = np.stack(
            [
                motion.zone_margin(
                    pos[:, i],
                    heading[:, i],
                    pr.world.fleet.loiter_radius[i],
                    est,
                    cons,
                    pr.world.fleet.loiter_half_turn[i],
                )
                for i in range(2)
            ],
            -1,
        )
        assert np.sum(m != zone) > 20, off
    assert np.sum(pair < -1.0) > 20 and np.all(np.isfinite(pair))
    assert margin_mismatches(fastloop.kernel_inputs(pr, "E", motion.FEASIBILITY_TOL)) is None


def kernel_input_swaps(inputs):
    """(label, KernelInputs) with two same-typed fields swapped, for every such pair, and with
    two entries (rows, columns) of one array field swapped, for every such pair."""
    fields = [(g, f) for g in inputs._fields for f in getattr(inputs, g)._fields]

    def get(g, f):
        return getattr(getattr(inputs, g), f)

    def put(inp, g, f, v):
        return inp._replace(**{g: getattr(inp, g)._replace(**{f: v})})

    def kind(v):
        return (np.ndarray, v.dtype, v.shape) if isinstance(v, np.ndarray) else type(v)

    out = []
    for (g1, f1), (g2, f2) in itertools.combinations(fields, 2):
        a, b = get(g1, f1), get(g2, f2)
        if kind(a) == kind(b):
            out.append((f"{g1}.{f1} <-> {g2}.{f2}", put(put(inputs, g1, f1, b), g2, f2, a)))
    for g, f in fields:
        a = get(g, f)
        if not isinstance(a, np.ndarray):
            continue
        for axis in range(a.ndim):
            for i, j in itertools.combinations(range(a.shape[axis]), 2):
                b = a.copy()
                idx: list[Any] = [slice(None)] * a.ndim
                idx[axis] = [i, j]
                b[tuple(idx)] = b[tuple(idx[:axis] + [[j, i]] + idx[axis + 1 :])]
                out.append((f"{g}.{f} entries {i} <-> {j} along axis {axis}", put(inputs, g, f, b)))
    return out


# Swaps no check here can see, and why.
UNSEEN_SWAPS = {
    # c (sigma n1 - sigma n2) against sigma (c n1 - c n2): the same to rounding, so no check with a
    # tolerance sees it (tests/test_golden.py compares the numba metrics to 1e-6 relative).
    "loop.c <-> loop.sigma_toa",
}


def test_swapped_kernel_inputs_are_caught():
    """Swapping any two same-typed fields of KernelInputs, or two entries of one, makes
    test_compiled_runs_equal_numpy_until_the_step_handed_back or test_kernel_margins_equal_motion fail."""
    refs = references()
    inputs = {name: fastloop.kernel_inputs(pr, c, motion.FEASIBILITY_TOL) for name, (c, pr, *_) in refs.items()}
    base = fastloop.kernel_inputs(asym_problem(), "E", motion.FEASIBILITY_TOL)
    swaps = {name: dict(kernel_input_swaps(inp)) for name, inp in inputs.items()}
    labels = [label for label, _ in kernel_input_swaps(base)]
    assert len(labels) > 100 and all(list(s) == labels for s in swaps.values())
    unseen = []
    for label, swapped in kernel_input_swaps(base):
        seen = margin_mismatches(swapped) is not None or any(
            loop_mismatches(name, swaps[name][label]) is not None for name in refs
        )
        if not seen:
            unseen.append(label)
    assert set(unseen) == UNSEEN_SWAPS, f"swaps no check catches: {sorted(set(unseen) - UNSEEN_SWAPS)}"


def test_draws_must_fit_the_inputs():
    pr = problem(duration=20.0)
    inputs = fastloop.kernel_inputs(pr, "D", motion.FEASIBILITY_TOL)
    z = sim.standard_normals(pr, np.arange(3))
    for bad in (z[:, :-1], z[:, :, :1], z[0]):
        with pytest.raises(ValueError, match="std_normal"):
            fastloop.run_kernel(inputs, bad)


def test_scalar2_is_the_file_the_kernel_cache_is_pinned_to():
    digest = fastloop.closed_forms_digest()
    assert digest == fastloop.CLOSED_FORMS_SHA256, (
        "foxhunt/closed_forms.py changed. numba's on-disk cache of the fastloop kernels, which inline its "
        "functions, does not see edits of closed_forms.py, so fastloop compiles without the cache until the "
        f'pin is updated: set CLOSED_FORMS_SHA256 = "{digest}" in foxhunt/sim/fastloop.py.'
    )
