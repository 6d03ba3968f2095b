"""Figures: where the legend, the zoom inset and the titles land once drawn,
and the sweep figure's axis labels. Bounding boxes come from the Agg renderer."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from foxhunt.apps import sweep as sweeps
from foxhunt.outputs import plots
from foxhunt.scenario import load_scenario
from foxhunt.scenario_to_problem import problem_from_scenario
from foxhunt.sim import simulate


def drawn(fig):
    """fig drawn with Agg (layout done, ticks placed); its renderer."""
    canvas = FigureCanvasAgg(fig)
    canvas.draw()
    return canvas.get_renderer()


@pytest.fixture(scope="module")
def runs():
    """Run 0 of the default scenario (the run figure's) with two planners: what `run` and `montecarlo` draw."""
    problem = problem_from_scenario(load_scenario("default"))
    out = {}
    for planner in ("gradient", "toward"):
        tr = simulate(problem, planner, "D", [0]).kept_trajectories()
        out[planner] = (tr.positions[0], tr.est[0], tr.cov[0], tr.bound[0])
    return problem, out


def check_trajectory_axes(fig, axes, renderer):
    legend = (fig.legends or [a.legend_ for a in fig.axes if a.legend_])[0].get_window_extent(renderer)  # one
    for ax in axes:
        assert not legend.overlaps(ax.get_window_extent(renderer))  # the legend covers no track
        (ins,) = ax.child_axes  # the zoom inset: the final ellipses are metres in a 20 km plot
        box = ins.get_tightbbox(renderer)  # with its tick labels and title
        assert not legend.overlaps(box)
        assert not ins.title.get_window_extent(renderer).overlaps(ax.title.get_window_extent(renderer))
        outer = ax.get_window_extent(renderer)  # the inset, title included, stays inside its panel
        assert outer.x0 <= box.x0 and box.x1 <= outer.x1 and outer.y0 <= box.y0 and box.y1 <= outer.y1


def test_run_figure_legend_and_inset_do_not_collide(runs):
    problem, tracks = runs
    pos, est, cov, bound = tracks["gradient"]
    world = problem.world
    fig, _ = plots.run_figures(
        problem.times, pos, est, cov, world.truth, bound, world.constraints, "default: gradient-D, run 0"
    )
    renderer = drawn(fig)
    check_trajectory_axes(fig, fig.axes[:1], renderer)
    labels = [t.get_text() for t in fig.legends[0].get_texts()]  # one entry each
    assert labels == ["UAV 1", "UAV 2", "estimate", "95 % ellipse", "emitter", "standoff"]


def test_trajectories_figure_legend_and_insets_do_not_collide(runs):
    problem, tracks = runs
    panels = {f"{p} (run 0)": v[:3] for p, v in tracks.items()}
    panels["again"] = panels["gradient (run 0)"]  # three panels: a full row of the small multiples
    fig = plots.trajectories_figure(panels, problem.world.truth, problem.world.constraints)
    renderer = drawn(fig)
    visible = [ax for ax in fig.axes if ax.get_visible() and ax.child_axes]
    assert len(visible) == 3
    check_trajectory_axes(fig, visible, renderer)


def test_trajectories_grid_figure_in_two_columns_with_panels_of_their_own(runs):
    """docs/planners.md's figures: four panels in 2 x 2 against one truth, and panels that bring
    their own truth and constraints (several scenarios); legend and insets clear of the tracks."""
    problem, tracks = runs
    world = problem.world
    panels = {f"{p} {i}": tracks[p][:3] for p in tracks for i in range(2)}
    fig = plots.trajectories_grid_figure(panels, world.truth, world.constraints, cols=2)
    renderer = drawn(fig)
    visible = [ax for ax in fig.axes if ax.get_visible() and ax.child_axes]
    assert len(visible) == 4
    check_trajectory_axes(fig, visible, renderer)
    x0 = sorted({round(ax.get_position().x0, 3) for ax in visible})
    assert len(x0) == 2  # two columns
    own = {k: (*v, world.truth + 100.0, None) for k, v in panels.items()}
    fig = plots.trajectories_grid_figure(own, cols=4)
    drawn(fig)
    (star,) = [ln for ln in fig.axes[0].lines if ln.get_marker() == "*"]
    assert np.allclose(np.asarray(star.get_xydata())[0], world.truth + 100.0)  # each panel's own truth


def test_rmse_bound_ratio_figure_draws_the_ratio_of_each_configuration():
    t = np.arange(5.0)
    rmse = {"a": np.array([4.0, 3, 2, 1, 1]), "b": np.array([8.0, 6, 4, 2, 2])}
    bound = {"a": np.ones(5), "b": np.full(5, 2.0)}
    fig = plots.rmse_bound_ratio_figure(t, rmse, bound, "title", threshold=3.0, target=1.15)
    drawn(fig)
    left, right = fig.axes
    assert [ln.get_label() for ln in right.lines[:2]] == ["a", "b"]
    assert np.allclose(right.lines[1].get_ydata(), rmse["b"] / bound["b"])
    assert any(np.allclose(ln.get_ydata(), 3.0) for ln in left.lines)  # the threshold line


def test_inset_takes_the_corner_with_the_fewest_points():
    """Tracks through the upper-right corner: the inset goes to the next free corner (upper left)."""
    k = 100
    s = np.linspace(0.0, 1.0, k + 1)
    positions = np.stack([np.stack([10000 * s, 10000 * s], -1), np.stack([5000 + 5000 * s, 9500 + 500 * s], -1)], 1)
    truth = np.array([5000.0, 5000.0])
    est = truth + 1000 * (1 - s)[:, None] ** 4
    cov = np.eye(2) * (1.0 + 1e6 * (1 - s) ** 8)[:, None, None]
    fig = Figure(layout="constrained")
    ax = fig.subplots()
    plots.plot_trajectories(ax, positions, est, cov, truth)
    (ins,) = ax.child_axes
    cx, cy = ax.transAxes.inverted().transform(ins.get_window_extent(drawn(fig))).mean(axis=0)
    x0, y0 = plots.INSET_CORNERS[1]  # the equal aspect shrinks the box within its corner
    assert x0 < cx < x0 + plots.INSET_SIZE and y0 < cy < y0 + plots.INSET_SIZE


SWEEP = """runs = 1
[grid]
"measurement.sigma_toa" = [1e-8, 2e-8, 4e-8]
"uav.speed" = [30.0, 100.0, 300.0]
"planner.grid" = [3, 9]
planner = ["gradient", "straight"]
"""


@pytest.mark.parametrize(
    "key, xlabel, ticks",
    [
        ("measurement.sigma_toa", "measurement.sigma_toa [s]", ["1e-08", "2e-08", "4e-08"]),  # was an offset '1e-8'
        ("uav.speed", "uav.speed [m/s]", ["30.0", "100.0", "300.0"]),  # log x: was '3x10^1', ... '3x10^2'
        ("planner.grid", "planner.grid", ["3", "9"]),  # no unit: the key alone
    ],
)
def test_sweep_figure_has_the_unit_and_the_values_as_tick_labels(key, xlabel, ticks):
    study = sweeps.parse_sweep(SWEEP, Path("s.toml"))
    records = [
        {"key": c.key, "values": c.values, "label": c.label, "summary": {"final_rmse": 1.0 + i, "final_bound": 0.5 + i}}
        for i, c in enumerate(study.cells)
    ]
    x, labels, series, styles = sweeps.figure_series(study, records, key)
    fig = plots.sweep_figure(x, labels, sweeps.axis_label(key), series, styles, "s.toml")
    drawn(fig)
    for ax in fig.axes:
        assert ax.get_xlabel() == xlabel
        assert [t.get_text() for t in ax.get_xticklabels()] == ticks
        assert all(t.get_text() == "" for t in ax.get_xticklabels(minor=True))
        assert ax.xaxis.get_offset_text().get_text() == ""


def test_axis_label_strips_the_uav_index_to_find_the_unit():
    assert sweeps.axis_label("uav[2].max_turn_rate") == "uav[2].max_turn_rate [deg/s]"
    assert sweeps.axis_label("prior.std") == "prior.std [m]"
    assert sweeps.axis_label("config") == "config"
