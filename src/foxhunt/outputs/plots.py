"""Figures. The only module that imports matplotlib; functions take arrays and an axis.

Figures are built with matplotlib's object-oriented API (no pyplot, no GUI
backend) and saved atomically.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import numpy as np
from matplotlib.axes import Axes
from matplotlib.figure import Figure
from matplotlib.patches import Circle, Ellipse, Rectangle
from matplotlib.ticker import MaxNLocator, NullLocator

from foxhunt.linalg import (
    CHI2_95_2DOF,  # one source for the 95 % quantile (chi-square, 2 dof)
)
from foxhunt.outputs.files import atomic_write
from foxhunt.planning.motion import Constraints


def error_ellipse(ax: Axes, mean: np.ndarray, cov: np.ndarray, **kw) -> Ellipse:
    """Draw the 95 % ellipse of N(mean (2,), cov (2, 2)) [m]."""
    w, v = np.linalg.eigh(cov)
    angle = np.degrees(np.arctan2(v[1, 1], v[0, 1]))
    width, height = 2.0 * np.sqrt(CHI2_95_2DOF * np.maximum(w[::-1], 0.0))
    e = Ellipse((float(mean[0]), float(mean[1])), width, height, angle=angle, fill=False, **kw)
    ax.add_patch(e)
    return e


def plot_trajectories(
    ax: Axes,
    positions: np.ndarray,
    est: np.ndarray,
    cov: np.ndarray,
    truth: np.ndarray,
    constraints: Constraints | None = None,
    ellipses: int = 6,
    title: str | None = None,
    zoom: bool = True,
) -> None:
    """UAV tracks positions (K+1, N, 2), the estimate est (K+1, 2) with 95 % ellipses
    from cov (K+1, 2, 2) at `ellipses` steps, the truth (2,) [m]; with `zoom`, an inset
    around the final estimate (ellipses at K/2, 3K/4 and K) when they are too small to see."""
    n = positions.shape[1]
    for i in range(n):
        line = ax.plot(positions[:, i, 0], positions[:, i, 1], lw=1.2, label=f"UAV {i + 1}")[0]
        ax.plot(*positions[0, i], "o", color=line.get_color(), ms=4)
        ax.plot(*positions[-1, i], ">", color=line.get_color(), ms=5)
    ax.plot(est[:, 0], est[:, 1], ".-", color="0.5", ms=2, lw=0.6, label="estimate")
    ks = np.unique(np.geomspace(1, len(est) - 1, ellipses).astype(int)) if len(est) > 1 else [0]
    for j, k in enumerate([0, *ks]):
        error_ellipse(
            ax,
            est[k],
            cov[k],
            color="C3",
            lw=0.8,
            alpha=0.3 + 0.7 * j / max(len(ks), 1),
            label="95 % ellipse" if j == 0 else None,
        )
    ax.plot(*truth, "*", color="k", ms=12, label="emitter")
    if constraints is not None:
        for c, r in zip(constraints.no_fly_centers, constraints.no_fly_radii):
            ax.add_patch(Circle(c, r, color="C1", alpha=0.25, label="no-fly"))
        if constraints.standoff:
            ax.add_patch(
                Circle(est[-1], constraints.standoff, fill=False, ls="--", color="0.3", lw=0.8, label="standoff")
            )
        if constraints.area is not None:
            (x0, y0), (x1, y1) = constraints.area
            ax.add_patch(Rectangle((x0, y0), x1 - x0, y1 - y0, fill=False, color="0.3", lw=0.8))
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("east [m]")
    ax.set_ylabel("north [m]")
    if title:
        ax.set_title(title, fontsize=9)
    if zoom and len(est) > 2:
        _zoom_on_the_estimate(ax, est, cov, truth, np.concatenate([positions.reshape(-1, 2), est]))


INSET_SIZE = 0.30  # of the axes, each way
# Inset corners (x0, y0) in axes fractions, in order of preference. The margins keep the inset's
# tick labels and title inside the axes: clear of the panel title above and of the legend,
# which is outside the axes (trajectory_legend).
INSET_CORNERS = (
    (1 - INSET_SIZE - 0.02, 1 - INSET_SIZE - 0.09),
    (0.09, 1 - INSET_SIZE - 0.09),
    (1 - INSET_SIZE - 0.02, 0.08),
    (0.09, 0.08),
)


def _zoom_on_the_estimate(
    ax: Axes, est: np.ndarray, cov: np.ndarray, truth: np.ndarray, drawn: np.ndarray
) -> Axes | None:
    """An inset around the final estimate, where the late ellipses would be too small to see,
    in the corner that covers the fewest of the drawn points (M, 2) [m]; None if not needed."""
    half = 3.0 * np.sqrt(CHI2_95_2DOF * np.linalg.eigvalsh(cov[-1])[-1]) + np.linalg.norm(est[-1] - truth)
    xlim, ylim = ax.get_xlim(), ax.get_ylim()
    if half > 0.02 * max(xlim[1] - xlim[0], ylim[1] - ylim[0]):
        return None  # the ellipses are visible as they are
    # The limits before drawing (the equal aspect widens one of them): close enough to pick a corner.
    fx = (drawn[:, 0] - xlim[0]) / (xlim[1] - xlim[0])
    fy = (drawn[:, 1] - ylim[0]) / (ylim[1] - ylim[0])
    # Points under the inset or under its tick labels and title (about 0.09 beside it).
    covered = [
        np.count_nonzero((fx > x0 - 0.09) & (fx < x0 + INSET_SIZE) & (fy > y0 - 0.08) & (fy < y0 + INSET_SIZE + 0.09))
        for x0, y0 in INSET_CORNERS
    ]
    ins = ax.inset_axes((*INSET_CORNERS[int(np.argmin(covered))], INSET_SIZE, INSET_SIZE))
    rel = est - truth  # the inset is in metres from the emitter, so its ticks stay short
    k = len(est) - 1
    for j, kk in enumerate(sorted({k // 2, (3 * k) // 4, k})):
        error_ellipse(ins, rel[kk], cov[kk], color="C3", lw=0.8, alpha=0.4 + 0.3 * j)
    ins.plot(rel[:, 0], rel[:, 1], ".-", color="0.5", ms=2, lw=0.6)
    ins.plot(0.0, 0.0, "*", color="k", ms=9)
    ins.set_xlim(rel[-1, 0] - half, rel[-1, 0] + half)
    ins.set_ylim(rel[-1, 1] - half, rel[-1, 1] + half)
    ins.set_aspect("equal")
    ins.locator_params(nbins=3)
    ins.tick_params(labelsize=6)
    ins.set_title("from the emitter [m]", fontsize=7)
    return ins


def trajectory_legend(fig: Figure, ax: Axes) -> None:
    """One legend for the figure, below the axes (outside them, so it covers no track and no
    inset), from ax's labelled artists (one entry per label)."""
    handles, labels = ax.get_legend_handles_labels()
    unique = dict(zip(labels, handles))  # several no-fly circles: one entry
    ncols = max(1, min(len(unique), int(fig.get_figwidth() / 1.2)))
    fig.legend(list(unique.values()), list(unique), loc="outside lower center", ncols=ncols, fontsize=7, frameon=False)


def plot_error_vs_bound(
    ax: Axes, t: np.ndarray, error: np.ndarray, bound: np.ndarray, sqrt_trace_p: np.ndarray, error_label: str = "error"
) -> None:
    """Estimation error, sqrt(trace P) and the bound over time (log scale) [m]."""
    ax.semilogy(t, error, label=error_label)
    ax.semilogy(t, sqrt_trace_p, "--", label="sqrt(trace P)")
    ax.semilogy(t, bound, "k:", label="bound")
    ax.set_xlabel("t [s]")
    ax.set_ylabel("[m]")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)


def plot_rmse_vs_bound(
    ax: Axes, t: np.ndarray, rmse: Mapping[str, np.ndarray], bound: Mapping[str, np.ndarray]
) -> None:
    """RMSE (solid) and bound (dotted, same colour) of every configuration, log scale [m]."""
    for j, label in enumerate(rmse):
        ax.semilogy(t, rmse[label], color=f"C{j}", label=label)
        ax.semilogy(t, bound[label], ":", color=f"C{j}")
    ax.set_xlabel("t [s]")
    ax.set_ylabel("RMSE (solid), bound (dotted) [m]")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)


def plot_anees(ax: Axes, t: np.ndarray, anees: Mapping[str, np.ndarray], interval: tuple[float, float]) -> None:
    """ANEES of every configuration with the 95 % interval of a consistent filter."""
    for j, label in enumerate(anees):
        ax.semilogy(t, anees[label], color=f"C{j}", label=label)
    ax.axhspan(*interval, color="0.8", alpha=0.6, label="95 % interval")
    ax.set_xlabel("t [s]")
    ax.set_ylabel("ANEES")
    ax.grid(True, which="both", alpha=0.3)


def run_figures(t, positions, est, cov, truth, bound, constraints, title) -> tuple[Figure, Figure]:
    """One run: (trajectories with the estimate and its ellipses, error against the bound); truth (2,) or,
    for a moving emitter, (K+1, 2) [m] per step (the star at its last, its path dotted)."""
    truth = np.broadcast_to(truth, est.shape)
    fig_tr = Figure(figsize=(6.4, 5.6), layout="constrained")
    ax = fig_tr.subplots()
    plot_trajectories(ax, positions, est, cov, truth[-1], constraints, title=title)
    if np.any(truth != truth[0]):
        ax.plot(truth[:, 0], truth[:, 1], ":", color="k", lw=1)
    trajectory_legend(fig_tr, ax)
    fig_err = Figure(figsize=(6.4, 4.2), layout="constrained")
    ax = fig_err.subplots()
    err = np.linalg.norm(est - truth, axis=-1)
    plot_error_vs_bound(ax, t, err, bound, np.sqrt(cov[:, 0, 0] + cov[:, 1, 1]))
    ax.set_title(f"{title}: error against the bound", fontsize=9)
    return fig_tr, fig_err


def comparison_figure(t, rmse, bound, anees, interval, title) -> Figure:
    """Monte Carlo: RMSE against the bound for every configuration, and ANEES."""
    fig = Figure(figsize=(11, 4.5), layout="constrained")
    ax1, ax2 = fig.subplots(1, 2)
    plot_rmse_vs_bound(ax1, t, rmse, bound)
    ax1.set_title(title, fontsize=9)
    plot_anees(ax2, t, anees, interval)
    ax2.set_title("ANEES (1 = consistent)", fontsize=9)
    return fig


def trajectories_figure(panels: Mapping[str, tuple], truth, constraints) -> Figure:
    """Small multiples: one run of every configuration; panels label -> (positions, est, cov)."""
    n = len(panels)
    cols = min(n, 3)
    rows = -(-n // cols)
    fig = Figure(figsize=(4.2 * cols, 4.0 * rows), layout="constrained")
    axes = np.atleast_1d(fig.subplots(rows, cols, squeeze=False)).ravel()
    for ax, (label, (pos, est, cov)) in zip(axes, panels.items()):
        plot_trajectories(ax, pos, est, cov, truth, constraints, title=label)
    for ax in axes[n:]:
        ax.set_visible(False)
    trajectory_legend(fig, axes[0])  # every panel has the same entries
    return fig


def trajectories_grid_figure(panels: Mapping[str, tuple], truth=None, constraints=None, cols: int = 3) -> Figure:
    """Small multiples in `cols` columns: panels label -> (positions, est, cov) drawn against the
    shared truth (2,) [m] and constraints, or (positions, est, cov, truth, constraints) with their
    own (one run of each of several scenarios)."""
    n = len(panels)
    cols = max(1, min(n, cols))
    rows = -(-n // cols)
    fig = Figure(figsize=(4.2 * cols, 4.0 * rows), layout="constrained")
    axes = np.atleast_1d(fig.subplots(rows, cols, squeeze=False)).ravel()
    for ax, (label, panel) in zip(axes, panels.items()):
        pos, est, cov, *own = panel
        tru, cons = own if own else (truth, constraints)
        plot_trajectories(ax, pos, est, cov, tru, cons, title=label)
        ax.xaxis.set_major_locator(MaxNLocator(5))  # east ticks in km steps stay apart at this width
    for ax in axes[n:]:
        ax.set_visible(False)
    # one legend for all panels: the union of their entries (panels may differ in UAVs and zones)
    unique: dict = {}
    for ax in axes[:n]:
        for handle, label in zip(*ax.get_legend_handles_labels()):
            unique.setdefault(label, handle)
    unique = dict(sorted(unique.items(), key=lambda kv: not kv[0].startswith("UAV ")))  # the UAVs first (stable)
    ncols = max(1, min(len(unique), int(fig.get_figwidth() / 1.2)))
    fig.legend(list(unique.values()), list(unique), loc="outside lower center", ncols=ncols, fontsize=7, frameon=False)
    return fig


def rmse_bound_ratio_figure(
    t,
    rmse: Mapping[str, np.ndarray],
    bound: Mapping[str, np.ndarray],
    title: str,
    threshold: float | None = None,
    target: float | None = None,
) -> Figure:
    """Monte Carlo: RMSE (solid) and bound (dotted) of every configuration over time, with an
    optional threshold line [m] (left), and RMSE / bound with an optional target (right)."""
    fig = Figure(figsize=(11, 4.5), layout="constrained")
    ax1, ax2 = fig.subplots(1, 2)
    plot_rmse_vs_bound(ax1, t, rmse, bound)
    if threshold is not None:
        ax1.axhline(threshold, color="0.4", ls="--", lw=0.8)
        ax1.annotate(
            f"{threshold:g} m",
            (t[-1], threshold),
            xytext=(-4, 3),
            textcoords="offset points",
            ha="right",
            fontsize=7,
            color="0.3",
        )
    ax1.set_title(title, fontsize=9)
    plot_rmse_ratio(ax2, t, {label: rmse[label] / bound[label] for label in rmse}, target)
    ax2.set_title("RMSE / bound (1 = the path's CRLB reached)", fontsize=9)
    return fig


def plot_sweep_lines(
    ax: Axes, x: np.ndarray, series: Mapping[str, np.ndarray], styles: Mapping[str, tuple[int, str]]
) -> None:
    """One line per name over x (n,); series name -> values (n,), NaN where a cell is missing;
    styles name -> (colour index, line style)."""
    for name, y in series.items():
        colour, line = styles[name]
        ax.plot(x, y, marker="o", ls=line, color=f"C{colour % 10}", ms=4, label=name)


def sweep_figure(
    x: np.ndarray,
    ticklabels: list[str],
    xlabel: str,
    series: Mapping[str, tuple],
    styles: Mapping[str, tuple[int, str]],
    title: str,
) -> Figure:
    """Final RMSE (left) and final bound (right) [m] against a swept key's values x (n,), one
    tick at each, labelled ticklabels (n,) (a categorical key: x = 0..n-1); series name ->
    (rmse (n,), bound (n,)), styles name -> (colour index, line style)."""
    fig = Figure(figsize=(11, 4.5), layout="constrained")
    axes = fig.subplots(1, 2, sharey=True)
    log_x = len(x) > 1 and np.all(x > 0) and x.max() >= 10 * x.min()
    for ax, j, what in ((axes[0], 0, "final RMSE [m]"), (axes[1], 1, "final bound [m]")):
        plot_sweep_lines(ax, x, {name: v[j] for name, v in series.items()}, styles)
        ax.set_yscale("log")
        if log_x:
            ax.set_xscale("log")
        # Ticks at the swept values only, labelled as written: no offset text, no 3x10^2 minor labels.
        ax.set_xticks(x, ticklabels, rotation=20, fontsize=8)
        ax.xaxis.set_minor_locator(NullLocator())
        ax.set_xlabel(xlabel)
        ax.set_ylabel(what)
        ax.grid(True, which="both", alpha=0.3)
    axes[0].set_title(title, fontsize=9)
    axes[1].legend(fontsize=7, loc="best")
    return fig


def save_figure(fig: Figure, path: str | Path, dpi: int = 110) -> Path:
    return atomic_write(path, lambda f: fig.savefig(f, format="png", dpi=dpi), binary=True)


def plot_rmse_ratio(ax: Axes, t: np.ndarray, ratio: Mapping[str, np.ndarray], target: float | None = None) -> None:
    """RMSE / bound of every configuration over time (log scale), with an optional target line."""
    for j, label in enumerate(ratio):
        ax.semilogy(t, ratio[label], color=f"C{j}", label=label)
    ax.axhline(1.0, color="k", lw=0.8)
    if target is not None:
        ax.axhline(target, color="k", ls="--", lw=0.8, label=f"{target:g} x bound")
    ax.set_xlabel("t [s]")
    ax.set_ylabel("RMSE / bound")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)


def ratio_anees_figure(t, ratio, anees, interval, title, target: float | None = None) -> Figure:
    """Monte Carlo: RMSE / bound and ANEES (with its 95 % interval) of every configuration."""
    fig = Figure(figsize=(11, 4.5), layout="constrained")
    ax1, ax2 = fig.subplots(1, 2)
    plot_rmse_ratio(ax1, t, ratio, target)
    ax1.set_title(title, fontsize=9)
    plot_anees(ax2, t, anees, interval)
    ax2.legend(fontsize=8)
    ax2.set_title("ANEES (1 = consistent)", fontsize=9)
    return fig


def plot_rmse(ax: Axes, t: np.ndarray, rmse: Mapping[str, np.ndarray], bound: np.ndarray | None = None) -> None:
    """RMSE of every configuration over time (log scale) [m], with an optional bound."""
    for j, label in enumerate(rmse):
        ax.semilogy(t, rmse[label], color=f"C{j}", label=label)
    if bound is not None:
        ax.semilogy(t, bound, "k:", label="bound")
    ax.set_xlabel("t [s]")
    ax.set_ylabel("RMSE [m]")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)


def rmse_figure(t, rmse, title, bound=None) -> Figure:
    fig = Figure(figsize=(6.4, 4.4), layout="constrained")
    ax = fig.subplots()
    plot_rmse(ax, t, rmse, bound)
    ax.set_title(title, fontsize=9)
    return fig


def plot_gap_distribution(ax: Axes, gaps: Mapping[str, np.ndarray], xlabel: str = "J_gradient / J_search - 1") -> None:
    """Empirical CDF of per-step optimality gaps (positive values, log x axis); gaps label -> (S,)."""
    for j, label in enumerate(gaps):
        g = np.sort(np.asarray(gaps[label], dtype=float))
        g = g[g > 0]
        if g.size:
            ax.semilogx(g, np.arange(1, g.size + 1) / g.size, color=f"C{j}", label=label)
    ax.set_xlabel(xlabel)
    ax.set_ylabel("share of steps")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)


def rmse_gap_figure(t, rmse, bound, gaps, title_rmse: str, title_gap: str) -> Figure:
    """RMSE against the bound (left) and the distribution of per-step gaps (right)."""
    fig = Figure(figsize=(11, 4.2), layout="constrained")
    ax1, ax2 = fig.subplots(1, 2)
    plot_rmse_vs_bound(ax1, t, rmse, bound)
    ax1.set_title(title_rmse, fontsize=9)
    plot_gap_distribution(ax2, gaps)
    ax2.set_title(title_gap, fontsize=9)
    return fig


def plot_located(
    ax: Axes,
    tracks: Mapping[int, np.ndarray],
    used: np.ndarray,
    unused: np.ndarray,
    cov: np.ndarray,
    batch: np.ndarray | None = None,
    legend: bool = True,
) -> None:
    """`foxhunt locate`'s picture in metres east and north of the estimate (at the origin of ax):
    each UAV's track (id -> (L, 2) [m]), the UAV positions of the emissions the estimator took
    in (used (U, 2)) and of the others (unused (R, 2): impossible, rejected by the gate or
    degenerate), the estimate with its 95 % ellipse (cov (2, 2) [m^2]), the batch MAP (2,)."""
    for j, (uid, tr) in enumerate(tracks.items()):
        ax.plot(tr[:, 0], tr[:, 1], lw=2.4, alpha=0.55, color=f"C{j % 10}", label=f"UAV {uid}")
        ax.plot(*tr[0], "o", color=f"C{j % 10}", ms=4)
    if len(used):
        ax.plot(used[:, 0], used[:, 1], ".", color="k", ms=1.5, label=f"fixes of the emissions used ({len(used)})")
    if len(unused):
        ax.plot(unused[:, 0], unused[:, 1], "x", color="C3", ms=4, label=f"fixes of emissions not used ({len(unused)})")
    error_ellipse(ax, np.zeros(2), cov, color="C3", lw=1.2, label="95 % ellipse")
    if batch is not None:
        ax.plot(*batch, "+", color="C2", ms=9, mew=1.5, label="batch MAP")
    ax.plot(0.0, 0.0, "*", color="k", ms=10, label="estimate")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("east of the estimate [m]")
    ax.set_ylabel("north of the estimate [m]")
    ax.grid(True, alpha=0.3)
    if legend:
        ax.legend(fontsize=7, loc="best")


def locate_figure(
    tracks: Mapping[int, np.ndarray],
    used: np.ndarray,
    unused: np.ndarray,
    cov: np.ndarray,
    batch: np.ndarray | None,
    title: str,
) -> Figure:
    """Two panels of plot_located: the whole flight, and the estimate close up (1.6 times its
    ellipse's semi-major axis each way, wider to show the batch MAP if it is near)."""
    fig = Figure(figsize=(11, 5.2), layout="constrained")
    whole, close = fig.subplots(1, 2)
    plot_located(whole, tracks, used, unused, cov, batch)
    whole.set_title(title, fontsize=9)
    plot_located(close, tracks, used, unused, cov, batch, legend=False)
    axes = np.sqrt(CHI2_95_2DOF * np.maximum(np.linalg.eigvalsh(cov)[::-1], 0.0))
    half = 1.6 * float(axes[0])
    if batch is not None and np.linalg.norm(batch) < 10 * half:
        half = max(half, 1.3 * float(np.max(np.abs(batch))))
    half = max(half, 1.0)
    close.set_xlim(-half, half)
    close.set_ylim(-half, half)
    close.set_aspect("equal", adjustable="box")
    close.set_title(f"close up: 95 % ellipse, semi-axes {axes[0]:.3g} m and {axes[1]:.3g} m", fontsize=9)
    return fig


def toa_threshold_figure(
    curves: Mapping[str, tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]], threshold_db: float
) -> Figure:
    """The delay's threshold curve (docs/signals.md): per method, (SNR [dB] (S,), RMSE [s] (S,), the
    bound or predicted sigma [s] (S,), std(error / reported sigma) (S,)); left the RMSE and the bound
    against the SNR after integration (log scale), right the calibration, with the threshold below
    which measurements are left out."""
    fig = Figure(figsize=(11, 4.2))
    ax, bx = fig.subplots(1, 2)
    for j, (label, (snr, rmse, bound, ratio)) in enumerate(curves.items()):
        ax.semilogy(snr, rmse, "o-", color=f"C{j}", label=f"{label}: RMSE")
        ax.semilogy(snr, bound, "--", color=f"C{j}", label=f"{label}: bound / mean sigma")
        bx.plot(snr, ratio, "o-", color=f"C{j}", label=label)
    for a in (ax, bx):
        a.axvline(threshold_db, color="k", ls=":", lw=1, label=f"min_snr_db {threshold_db:g}")
        a.set_xlabel("SNR after integration [dB]")
        a.grid(True, which="both", alpha=0.3)
    ax.set_ylabel("delay error [s]")
    bx.axhspan(0.9, 1.2, color="0.9", label="[0.9, 1.2]")
    bx.set_ylabel("std(error / reported sigma)")
    bx.set_ylim(0, 3)
    ax.legend(fontsize=7)
    bx.legend(fontsize=7)
    fig.tight_layout()
    return fig
