"""Every output file of the commands, one writer each, in one registry.

A writer is `write(folder, report) -> list[Path]`: it writes its file(s) into `folder` (a staged
folder: the command moves it into place when every writer has succeeded) from a report object
(sim.studies.RunReport and StudyReport, flight.locating.LocateReport, flight.ingest.IngestReport)
and returns the paths written. `WRITERS` maps the output's name (docs/reference/outputs.md) to its
writer; a command lists the names it writes and calls `write(folder, report, names)`. A new
output format is one writer with one `@register_writer("name")` line, and its name in a
command's list.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from foxhunt import geodesy
from foxhunt.outputs import export, files

Writer = Callable[[Path, Any], list[Path]]
WRITERS: dict[str, Writer] = {}


def register_writer(name: str) -> Callable[[Writer], Writer]:
    """Decorator: the writer of the output `name` (each name once)."""

    def register(fn: Writer) -> Writer:
        if name in WRITERS:
            raise ValueError(f"a writer for {name!r} is registered already")
        WRITERS[name] = fn
        return fn

    return register


def write(folder: Path, report: Any, names: Sequence[str], workers: Any = None) -> dict[str, list[Path]]:
    """Run the writers of `names` on `report` into `folder`: name -> the paths written. In order,
    or on `workers` (a sim.processes.Workers: the figures, which take seconds each, drawn at once;
    every writer writes its own files)."""
    unknown = [n for n in names if n not in WRITERS]
    if unknown:  # before anything is written
        raise KeyError(f"no writer for {', '.join(unknown)} (registered: {', '.join(WRITERS)})")
    if workers is None:
        return {name: WRITERS[name](folder, report) for name in names}
    return dict(zip(names, workers.run([(_write_one, (name, folder, report)) for name in names])))


def _write_one(name: str, folder: Path, report: Any, *, progress: Any) -> list[Path]:
    return WRITERS[name](folder, report)


def _version() -> str:
    from foxhunt import __version__

    return __version__


@register_writer("summary.json")
def write_summary_json(folder: Path, report: Any) -> list[Path]:
    """summary.json of a run or a study: the version, then the report's summary."""
    return [files.write_json(folder / "summary.json", {"version": _version(), **report.summary})]


# --------------------------------------------------------------------------- one run


@register_writer("trajectory.csv")
def write_trajectory_csv(folder: Path, report: Any) -> list[Path]:
    """One row per step (SPEC section 6), with the geodetic columns appended when there is an origin."""
    problem, tr, world = report.problem, report.trajectories, report.problem.world
    rows = files.trajectory_rows(tr, problem.times, world.fleet.altitude)
    header = files.trajectory_columns(problem.n_uav, files.moving_trajectories(tr))
    if report.origin is not None:  # appended columns, the SPEC's stay as they are
        header = header + files.trajectory_geodetic_columns(problem.n_uav)
        extra = files.trajectory_geodetic_values(report.uav_latlon, report.est_latlon)
        rows = [row + more for row, more in zip(rows, extra)]
    return [files.write_csv(folder / "trajectory.csv", header, rows)]


def plan_name(i: int) -> str:
    """The QGroundControl mission file of UAV i (0-based)."""
    return f"uav{i + 1}.plan"


@register_writer("uavN.plan")
def write_qgc_plans(folder: Path, report: Any) -> list[Path]:
    """uav1.plan, uav2.plan, ...: each UAV's track of run 0 as a flyable mission (needs an origin)."""
    from foxhunt.outputs import waypoint_missions

    world = report.problem.world
    assert report.origin is not None  # the command checks it before the run
    settings = waypoint_missions.settings(report.scenario.mission, world.fleet, world.constraints, report.scenario.name)
    plans = waypoint_missions.qgc_plans(
        report.trajectories.positions[0], world.fleet, world.constraints, report.origin, settings
    )
    return [export.write_qgc_plan(folder / plan_name(i), plan) for i, plan in enumerate(plans)]


@register_writer("trajectory.kml")
def write_run_kml(folder: Path, report: Any) -> list[Path]:
    """trajectory.kml: each UAV's track at the origin's height plus its altitude (as its mission flies
    it), the final estimate and its 95 % ellipse (needs an origin)."""
    problem, tr, origin, world = report.problem, report.trajectories, report.origin, report.problem.world
    assert origin is not None and report.uav_latlon is not None  # the command checks it before the run
    tracks = {}
    for i in range(problem.n_uav):
        ll = report.uav_latlon[:, i]
        tracks[i + 1] = np.column_stack([ll, np.full(len(ll), origin.altitude + world.fleet.altitude[i])])
    est_ll, ring = geodesy.estimate_latlon(tr.est[0][-1], tr.cov[0][-1], world.emitter_altitude, origin)
    desc = f"final estimate after {problem.steps} steps; the truth is at x {world.truth[0]:g} m, y {world.truth[1]:g} m"
    name = f"{report.scenario.name}: {report.label}"
    return [export.write_text(folder / "trajectory.kml", export.kml(tracks, est_ll, ring, name, desc))]


def _run_figures(report: Any):
    from foxhunt.outputs import plots  # matplotlib: imported by the writers that draw

    tr, world = report.trajectories, report.problem.world
    return plots.run_figures(
        report.problem.times,
        tr.positions[0],
        tr.est[0],
        tr.cov[0],
        tr.truth[0],
        tr.bound[0],
        world.constraints,
        report.title,
    )


@register_writer("trajectory.png")
def write_trajectory_png(folder: Path, report: Any) -> list[Path]:
    from foxhunt.outputs import plots

    return [plots.save_figure(_run_figures(report)[0], folder / "trajectory.png")]


@register_writer("error.png")
def write_error_png(folder: Path, report: Any) -> list[Path]:
    from foxhunt.outputs import plots

    return [plots.save_figure(_run_figures(report)[1], folder / "error.png")]


# --------------------------------------------------------------------------- a Monte Carlo study


@register_writer("CONFIG/metrics.csv")
def write_metrics(folder: Path, report: Any) -> list[Path]:
    """Every configuration's per-step metrics, at its row's metrics_file."""
    return [files.write_metrics_csv(folder / row["metrics_file"], report.tables[row["label"]]) for row in report.rows]


@register_writer("rmse_vs_bound.png")
def write_rmse_vs_bound_png(folder: Path, report: Any) -> list[Path]:
    from foxhunt.outputs import plots

    tables = report.tables
    fig = plots.comparison_figure(
        report.problem.times,
        {k: v["rmse"] for k, v in tables.items()},
        {k: v["bound"] for k, v in tables.items()},
        {k: v["anees"] for k, v in tables.items()},
        report.anees_interval,
        f"{report.scenario.name}: {report.runs} runs",
    )
    return [plots.save_figure(fig, folder / "rmse_vs_bound.png")]


@register_writer("trajectories.png")
def write_trajectories_png(folder: Path, report: Any) -> list[Path]:
    from foxhunt.outputs import plots

    world = report.problem.world
    fig = plots.trajectories_figure(report.panels, world.truth, world.constraints)
    return [plots.save_figure(fig, folder / "trajectories.png")]


def runs_chunk_columns(problem: Any, result: Any, origin: geodesy.Origin | None) -> dict[str, np.ndarray]:
    """A chunk's columns for the --save-runs file: trajectory.csv's, with its geodetic ones when there
    is an origin (the file itself is files.RunsWriter, written chunk by chunk during the study)."""
    tr = result.trajectories
    assert tr is not None  # simulate keeps them by default
    world = problem.world
    cols = files.trajectory_arrays(tr, problem.times, world.fleet.altitude)
    if origin is not None:  # as trajectory.csv
        uav_ll, est_ll = geodesy.tracks_latlon(
            tr.positions, world.fleet.altitude, tr.est, world.emitter_altitude, origin
        )
        cols.update(files.trajectory_geodetic_arrays(uav_ll, est_ll))
    return cols


# --------------------------------------------------------------------------- a located flight log


def _locate_description(report: Any) -> str:
    ell = report.estimate["ellipse95"]
    return (
        f"95 % ellipse {ell['semi_major']:.1f} m x {ell['semi_minor']:.1f} m, major axis bearing "
        f"{ell['bearing_deg']:.1f} deg; {report.located.emissions} emissions"
    )


@register_writer("locate.geojson")
def write_locate_geojson(folder: Path, report: Any) -> list[Path]:
    """QGIS: the tracks, the estimate and its 95 % ellipse, heights above the WGS-84 ellipsoid."""
    est, ell = report.estimate["estimate"], report.estimate["ellipse95"]
    props = {
        **est,
        "semi_major_m": ell["semi_major"],
        "semi_minor_m": ell["semi_minor"],
        "orientation_deg": ell["orientation_deg"],
        "emissions": report.located.emissions,
    }
    collection = export.geojson(report.located.track_geodetic, report.latlon, report.ring, props)
    return [export.write_geojson(folder / "locate.geojson", collection)]


@register_writer("locate.kml")
def write_locate_kml(folder: Path, report: Any) -> list[Path]:
    """Google Earth: the same, heights above mean sea level (EGM96)."""
    text = export.kml(
        report.located.track_geodetic,
        report.latlon,
        report.ring,
        f"foxhunt: {report.log_path.name}",
        _locate_description(report),
    )
    return [export.write_text(folder / "locate.kml", text)]


@register_writer("locate.json")
def write_locate_json(folder: Path, report: Any) -> list[Path]:
    """The estimate, its ellipse and fit, the settings, the counts and the batch MAP (docs/reference/flight-data.md)."""
    origin, log, res = report.origin, report.log, report.located
    return [
        files.write_json(
            folder / "locate.json",
            {
                "version": _version(),
                "log": str(report.log_path),
                "origin": {"latitude": origin.latitude, "longitude": origin.longitude, "altitude": origin.altitude},
                **report.estimate,
                "prior": {"mean": report.prior_mean.tolist(), "covariance": report.prior_cov.tolist()},
                "sigma_toa": report.sigma_toa,
                "emissions": res.emissions,
                "skipped_rows": log.skipped,
                "skipped_lines": log.skipped_lines,
                "impossible_emissions": res.impossible,
                "impossible_lines": res.impossible_lines,
                "batch_map": report.batch_map,
                "warning": report.warning,
            },
        )
    ]


@register_writer("locate.png")
def write_locate_png(folder: Path, report: Any) -> list[Path]:
    """Tracks and fixes in metres east and north of the estimate, the ellipse and the batch MAP."""
    from foxhunt.outputs import plots

    res, origin = report.located, report.origin

    def local(lat, lon, alt) -> np.ndarray:
        x, y, _ = geodesy.to_local(lat, lon, alt, origin)
        return np.stack([np.ravel(x), np.ravel(y)], axis=-1) - res.mean

    tracks = {uid: local(t[:, 0], t[:, 1], t[:, 2]) for uid, t in res.track_geodetic.items()}
    fixes = local(*report.log.fixes())
    mask = np.repeat(res.used_mask, [len(e.uav) for e in report.log.emissions])  # per fix: was its emission used?
    title = f"foxhunt locate {report.log_path.name}: {res.emissions} emissions"
    fig = plots.locate_figure(tracks, fixes[mask], fixes[~mask], res.cov, report.batch.mean - res.mean, title)
    return [plots.save_figure(fig, folder / "locate.png")]


# --------------------------------------------------------------------------- ingested logs


@register_writer("log.csv")
def write_ingested_log(folder: Path, report: Any) -> list[Path]:
    """locate's flight log from the autopilot logs and the TOA file."""
    from foxhunt.flight import ingest  # flight sits above outputs: imported when writing

    return [ingest.write_log(folder / "log.csv", report.result)]


@register_writer("ingest.json")
def write_ingest_json(folder: Path, report: Any) -> list[Path]:
    """What was read and how."""
    return [files.write_json(folder / "ingest.json", {"version": _version(), **report.summary})]


@register_writer("toa.csv")
def write_toa_csv(folder: Path, report: Any) -> list[Path]:
    """The TOAs of `foxhunt toa`: gps_time,uav,toa,sigma_toa,snr_db (SPEC section 8)."""
    from foxhunt.signal import toa  # signal sits above outputs: imported when writing

    return [files.write_csv(folder / "toa.csv", toa.COLUMNS, toa.csv_rows(report.result))]


@register_writer("toa.json")
def write_toa_json(folder: Path, report: Any) -> list[Path]:
    """What `foxhunt toa` read, did and dropped."""
    return [files.write_json(folder / "toa.json", {"version": _version(), **report.summary})]
