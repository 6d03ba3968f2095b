"""The workflow of `foxhunt locate`: the settings (a scenario's or the command line's), the prior,
the filter over the log, the batch MAP and the fit check, as one `LocateReport`.

Nothing here writes a file or prints: the command line hands the report to the output writers
(outputs.writers: locate.json, locate.geojson, locate.kml, locate.png).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from foxhunt import geodesy
from foxhunt import scenario as scenario_limits
from foxhunt.estimators import map_fit
from foxhunt.estimators.gnss_bias import LIVE_BIAS_REFUSED
from foxhunt.flight import flightlog
from foxhunt.flight.flightlog import FlightLog, Located, LogError
from foxhunt.models.tdoa import SPEED_OF_LIGHT
from foxhunt.scenario import Scenario, ScenarioError, load_scenario

DEFAULT_PRIOR_STD = 20000.0  # m, the prior's std without a scenario (or with --prior-std unset)


@dataclass
class LocateSettings:
    """What `foxhunt locate` was asked: the scenario (a file or built-in name) or None, and the
    overrides (None: the scenario's, or the defaults without one)."""

    scenario: str | None = None
    sigma_toa: float | None = None  # s
    uavs: int | None = None
    prior_std: float | None = None  # m
    emitter_altitude: float | None = None  # m above the WGS-84 ellipsoid
    estimator: str | None = None
    skip_bad: bool = False


@dataclass
class LocateReport:
    """A located log. origin: of the local frame; emitter_altitude: the emitter's up [m] in it;
    prior N(prior_mean (2,), prior_cov (2, 2)) [m, m^2]; located: the filter's result; batch: the
    batch MAP; estimate: flightlog.summary's report ({"estimate", "covariance", "ellipse95",
    "fit"}) with ring (P, 2) lat, lon [deg] its 95 % ellipse; batch_map: flightlog.batch_summary;
    warning: flightlog.fit_warning (None when the estimate fits)."""

    log_path: Path
    log: FlightLog
    origin: geodesy.Origin
    emitter_altitude: float
    sigma_toa: float
    prior_mean: np.ndarray
    prior_cov: np.ndarray
    located: Located
    batch: map_fit.BatchMap
    estimate: dict
    ring: np.ndarray
    batch_map: dict
    warning: str | None

    @property
    def latlon(self) -> list[float]:
        return [self.estimate["estimate"]["lat"], self.estimate["estimate"]["lon"]]


def scenario_and_uavs(settings: LocateSettings) -> tuple[Scenario | None, int]:
    """The scenario (or None, with the estimator override applied) and the UAV count."""
    sc = load_scenario(settings.scenario) if settings.scenario else None
    if sc is not None and sc.origin is None:
        raise ScenarioError(f"{settings.scenario}: locate needs an [origin] table to relate the scenario to GPS fixes")
    if sc is None and settings.sigma_toa is None:
        raise ScenarioError("locate: give --sigma-toa S (the TOA noise std in seconds) or --scenario")
    n_uav = settings.uavs or (len(sc.uav) if sc else 2)
    if sc is not None and settings.estimator:
        sc = sc.with_overrides(estimator={"method": settings.estimator})
    return sc, n_uav


def locate_log(path: Path, settings: LocateSettings, progress: Callable[[int], Any] | None = None) -> LocateReport:
    """Read the flight log at `path` and locate its emitter; progress(total emissions) returns a
    reporter (update(n), a context manager) for the filter's emissions.

    Raises ScenarioError for settings that cannot work (no noise given, a prior too wide for the
    noise), LogError for a log with a bad row, no usable emission or a non-finite result.
    """
    sc, n_uav = scenario_and_uavs(settings)
    if sc is not None and sc.estimator.model_position_errors and any(u.position_bias_std > 0.0 for u in sc.uav):
        raise ScenarioError(LIVE_BIAS_REFUSED.format(what="locate"))
    log = flightlog.read_log(path, n_uav, skip_bad=settings.skip_bad)
    if sc is not None:
        origin = sc.geodetic_origin()
        assert origin is not None  # checked by scenario_and_uavs
        sigma = settings.sigma_toa or sc.measurement.sigma_toa
        c, q = sc.propagation_speed, sc.estimator.process_noise
        z_e = sc.emitter.altitude if settings.emitter_altitude is None else settings.emitter_altitude - origin.altitude
    else:
        assert settings.sigma_toa is not None  # checked by scenario_and_uavs
        first = log.first_fix()
        h = 0.0 if settings.emitter_altitude is None else settings.emitter_altitude
        origin = geodesy.Origin(first.latitude, first.longitude, h)
        sigma, c, q, z_e = settings.sigma_toa, SPEED_OF_LIGHT, 0.0, 0.0
    if sc is not None and settings.prior_std is None:
        prior_mean, prior_cov = np.array(sc.prior.mean, dtype=float), sc.prior.matrix()
    else:
        std = settings.prior_std or DEFAULT_PRIOR_STD
        prior_mean, prior_cov = flightlog.centroid(log, origin), std**2 * np.eye(2)
    est_kw: dict = (
        {}
        if sc is None
        else {
            "estimator": sc.estimator.method,
            "params": sc.estimator.params(),
            "gate": sc.estimator.gate,
            "seed": sc.seed,
            "gate_patience": sc.estimator.gate_patience,
        }
    )
    if sc is None and settings.estimator:
        est_kw = {"estimator": settings.estimator}
    if sc is not None:  # the scenario's error models and an unknown emitter height, as `run` has them
        override_z = None if settings.emitter_altitude is None else z_e
        est_kw["model"], est_kw["height"] = flightlog.scenario_model(sc, settings.sigma_toa or None, override_z)
    widest, noise = math.sqrt(float(np.linalg.eigvalsh(prior_cov)[-1])), c * sigma
    if widest > scenario_limits.MAX_PRIOR_TO_NOISE * noise:  # as for a scenario: the filters break down
        raise ScenarioError(
            f"locate: the prior ({widest:g} m) is more than {scenario_limits.MAX_PRIOR_TO_NOISE:g} "
            f"times as wide as the range noise c x sigma_toa = {noise:g} m: give --prior-std"
        )
    try:
        if progress is None:
            res = flightlog.locate(log, origin, prior_mean, prior_cov, sigma, c, z_e, q, **est_kw)
        else:
            with progress(len(log.emissions)) as bar:
                res = flightlog.locate(
                    log, origin, prior_mean, prior_cov, sigma, c, z_e, q, **est_kw, progress=bar.update
                )
    except LogError as exc:  # no usable emission: say which log
        raise LogError(f"{path}: {exc}") from None
    report, ring = flightlog.summary(res, origin, z_e)
    # Within the validated ranges this should not happen; if the numerics still degenerate,
    # say so before anything is written (NaN is no JSON).
    if not all(np.all(np.isfinite(a)) for a in (res.mean, res.cov, ring)):
        raise LogError(f"{path}: the estimate came out non-finite (the TOAs and fixes fit no emitter position)")
    bmap = flightlog.locate_batch(res, prior_mean, prior_cov)
    if not (np.all(np.isfinite(bmap.mean)) and np.all(np.isfinite(bmap.cov))):
        raise LogError(f"{path}: the batch MAP came out non-finite (the TOAs and fixes fit no emitter position)")
    return LocateReport(
        path,
        log,
        origin,
        z_e,
        sigma,
        prior_mean,
        prior_cov,
        res,
        bmap,
        report,
        ring,
        flightlog.batch_summary(bmap, origin, z_e),
        flightlog.fit_warning(res, bmap),
    )
