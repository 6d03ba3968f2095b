"""Flight logs: recorded TOAs with the UAVs' GPS fixes, and the emitter located from them.

The log is a CSV file with a header line naming these columns (in any order):

  time   s    the emission's time tag; every row of one emission has the same time,
              the rows of one emission are consecutive, and times never decrease
  uav    -    the UAV's id, a whole number 1..N (UAV 1 is listed first in the scenario)
  lat    deg  WGS-84 latitude of the UAV at reception
  lon    deg  WGS-84 longitude
  alt    m    height above the WGS-84 ellipsoid (GPS height), |alt| <= MAX_ALT = 1e7
  toa    s    the time of arrival, relative to `time`, |toa| <= MAX_TOA = 1e4 (only
              differences between the UAVs of one emission are used, so any common offset cancels;
              relative times keep the full precision of a double: an absolute
              time of 1e9 s would keep only ~0.1 us, i.e. 30 m)

and optionally

  reference_toa  s  the time of arrival of the reference emitter's signal at the same UAV in the same
                    step (as toa, relative to `time`, |reference_toa| <= MAX_TOA): what a scenario that
                    calibrates the receivers' clocks against its [reference] needs (locate refuses such a
                    scenario without it); ignored otherwise
  sigma_toa      s  the row's own TOA sigma, 0 <= sigma_toa <= MAX_SIGMA_TOA = 1 (as `foxhunt toa` measures
                    it and `ingest` carries it): each emission's R is then
                    c^2 (diag(s_2^2, ..., s_n^2) + s_1^2 1 1^T) of its rows (the lowest id the reference)
                    instead of (c sigma_toa)^2 (I + 1 1^T); the plain TDOA model only

One emission is a run of consecutive rows with the same time, one row per UAV
that received it (at least two UAVs). Within an emission the lowest UAV id
present is the TDOA reference: z_j = c (toa_ref - toa_j).

The file may start with a UTF-8 byte-order mark (spreadsheet programs write one); a
header names each column once. Every bad row is an error naming its line (the header
is line 1): a malformed row (wrong cell count, not a number), a missing or NaN cell,
an unknown UAV id, lat/lon, alt or toa out of range, a UAV twice in one emission, a
time before the previous row's, an emission heard by one UAV only. With
skip_bad=True such a row (or single-UAV emission) is skipped and counted instead; a
bad header is always an error.
"""

from __future__ import annotations

import csv
import math
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import NamedTuple

import numpy as np

from foxhunt import estimators, geodesy
from foxhunt.estimators import fit, map_fit
from foxhunt.estimators.gnss_bias import heard_model, with_gnss_bias
from foxhunt.estimators.height import HeightPrior, height_bank
from foxhunt.models import tdoa
from foxhunt.models.base import MeasurementModel
from foxhunt.models.report import SensorReport, measurement
from foxhunt.models.transition import RandomWalk, TransitionModel
from foxhunt.scenario import ECHO, Scenario, echo
from foxhunt.scenario_to_problem import problem_from_scenario
from foxhunt.sim.sensor_errors import PositionErrors
from foxhunt.sim.summary import estimate_summary, fit_summary, fit_text

COLUMNS = ("time", "uav", "lat", "lon", "alt", "toa")
# the reference emitter's TOAs, for a scenario that calibrates the clocks; each row's own TOA sigma
OPTIONAL_COLUMNS = ("reference_toa", "sigma_toa")
MAX_SIGMA_TOA = 1.0  # s
# Beyond these the squared ranges and c * toa overflow or lose every digit; no real flight
# comes near: alt as `foxhunt plan`'s positions, toa relative to the emission's time tag.
MAX_ALT = 1e7  # m
MAX_TOA = 1e4  # s


class LogError(ValueError):
    """A bad flight log; the message is one line naming the file and line."""


@dataclass(frozen=True)
class Emission:
    """One emission: the UAVs that heard it, in increasing id order."""

    time: float  # s
    line: int  # the file line of its first row
    uav: np.ndarray  # (n,) ids 1..N
    lat: np.ndarray  # (n,) deg
    lon: np.ndarray  # (n,) deg
    alt: np.ndarray  # (n,) m, WGS-84 ellipsoid
    toa: np.ndarray  # (n,) s
    reference_toa: np.ndarray | None = None  # (n,) s, the reference emitter's (the optional column), or None
    sigma_toa: np.ndarray | None = None  # (n,) s, each row's own TOA sigma (the optional column), or None


@dataclass
class FlightLog:
    emissions: list[Emission]
    skipped: int = 0  # rows skipped with skip_bad
    skipped_lines: list[int] = field(default_factory=list)
    has_reference: bool = False  # the log has the reference_toa column
    has_sigma: bool = False  # the log has the sigma_toa column

    def fixes(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """lat, lon [deg], alt [m] (R,) of every row, emission by emission."""
        return (
            np.concatenate([e.lat for e in self.emissions]),
            np.concatenate([e.lon for e in self.emissions]),
            np.concatenate([e.alt for e in self.emissions]),
        )

    def first_fix(self) -> geodesy.Origin:
        e = self.emissions[0]
        return geodesy.Origin(float(e.lat[0]), float(e.lon[0]), float(e.alt[0]))


def _number(cell: str, name: str) -> float:
    text = cell.strip()
    if text == "":
        raise ValueError(f"missing {name}")
    try:
        v = float(text)
    except ValueError:
        raise ValueError(f"{name} is not a number: {echo(cell)}") from None
    if not math.isfinite(v):
        raise ValueError(f"{name} is {text if len(text) <= ECHO else echo(text)} (must be a finite number)")
    return v


def read_log(path: str | Path, n_uav: int, skip_bad: bool = False) -> FlightLog:
    """Parse and check a flight log whose UAV ids are 1..n_uav (see the module doc)."""
    path = Path(path)
    try:
        f = open(path, newline="", encoding="utf-8-sig")  # noqa: SIM115 - `with f` below; -sig: spreadsheets start CSV with a byte-order mark
    except OSError as exc:
        raise LogError(f"{path}: cannot read: {exc.strerror or exc}") from None
    with f:
        try:  # row by row: a long log is never held as text and parsed cells at once
            return parse_rows(csv.reader(f), n_uav, skip_bad, str(path))
        except (csv.Error, UnicodeDecodeError) as exc:
            raise LogError(f"{path}: not a readable CSV file: {exc}") from None


def parse_rows(rows: Iterable[list[str]], n_uav: int, skip_bad: bool = False, origin: str = "log") -> FlightLog:
    """The rows of a CSV file (header first) as a FlightLog; `origin` names the file in errors."""
    rows = iter(rows)
    first = next(rows, None)
    if first is None:
        raise LogError(f"{origin}: line 1: empty file (expected the header {','.join(COLUMNS)})")
    header = [h.strip() for h in first]
    missing = [c for c in COLUMNS if c not in header]
    unknown = [h for h in header if h not in COLUMNS + OPTIONAL_COLUMNS]
    duplicated = [c for c in COLUMNS + OPTIONAL_COLUMNS if header.count(c) > 1]
    if missing or unknown or duplicated:
        what = (
            f"missing column(s) {', '.join(missing)}"
            if missing
            else (
                f"unknown column(s) {', '.join(unknown)}"
                if unknown
                else f"duplicated column(s) {', '.join(duplicated)}"
            )
        )
        raise LogError(f"{origin}: line 1: bad header: {what} (expected {','.join(COLUMNS)})")
    col = {c: header.index(c) for c in COLUMNS + OPTIONAL_COLUMNS if c in header}
    where = [col[c] for c in COLUMNS]
    ref_col = col.get("reference_toa")
    sig_col = col.get("sigma_toa")

    log = FlightLog([], has_reference=ref_col is not None, has_sigma=sig_col is not None)
    group: list[
        tuple[int, tuple]
    ] = []  # (line, (time, uav, lat, lon, alt, toa, reference_toa, sigma_toa)) of the current emission
    last_time = -math.inf

    def bad(line: int, msg: str) -> None:
        if not skip_bad:
            raise LogError(f"{origin}: line {line}: {msg}")
        log.skipped += 1
        log.skipped_lines.append(line)

    def close_group() -> None:
        if not group:
            return
        if len(group) < 2:
            line, row = group[0]
            bad(line, f"the emission at time {row[0]!r} has a TOA from UAV {row[1]} only (need at least two UAVs)")
        else:
            g = np.array(sorted((r for _, r in group), key=lambda r: r[1]))  # (n, 8), by UAV id
            log.emissions.append(
                Emission(
                    time=group[0][1][0],
                    line=group[0][0],
                    uav=g[:, 1].astype(int),
                    lat=g[:, 2],
                    lon=g[:, 3],
                    alt=g[:, 4],
                    toa=g[:, 5],
                    reference_toa=None if ref_col is None else g[:, 6],
                    sigma_toa=None if sig_col is None else g[:, 7],
                )
            )
        group.clear()

    for i, cells in enumerate(rows, start=2):
        if len(cells) != len(header):
            if not cells or all(c.strip() == "" for c in cells):
                continue  # blank line
            bad(i, f"malformed row: {len(cells)} cells, expected {len(header)} ({','.join(header)})")
            continue
        try:
            try:  # the common case at once; any problem is told cell by cell (_number) below
                time, uav, lat, lon, alt, toa = (float(cells[j]) for j in where)
                if not math.isfinite(time + uav + lat + lon + alt + toa):
                    raise ValueError
            except ValueError:
                if all(c.strip() == "" for c in cells):
                    continue  # blank line (as many empty cells as the header's)
                time, uav, lat, lon, alt, toa = (_number(cells[col[c]], c) for c in COLUMNS)
            if uav != int(uav) or not 1 <= uav <= n_uav:
                raise ValueError(f"unknown UAV id {echo(cells[col['uav']].strip())} (ids are 1..{n_uav})")
            if not (-90.0 <= lat <= 90.0 and -180.0 <= lon <= 180.0):
                raise ValueError(f"lat/lon out of range: {lat!r}, {lon!r}")
            ref = math.nan if ref_col is None else _number(cells[ref_col], "reference_toa")
            sig = math.nan if sig_col is None else _number(cells[sig_col], "sigma_toa")
            if sig_col is not None and not 0.0 <= sig <= MAX_SIGMA_TOA:
                raise ValueError(f"sigma_toa {cells[sig_col].strip()[:40]} out of range (0 to {MAX_SIGMA_TOA:g} s)")
            for c, v, limit in (("alt", alt, MAX_ALT), ("toa", toa, MAX_TOA), ("reference_toa", ref, MAX_TOA)):
                if abs(v) > limit:
                    raise ValueError(
                        f"{c} {cells[col[c]].strip()[:40]} out of range (at most {limit:.0e} "
                        f"{'m' if c == 'alt' else 's'} in magnitude)".replace("e+0", "e")
                    )
        except ValueError as exc:
            bad(i, str(exc))
            continue
        if time < last_time:
            bad(i, f"time {time!r} is before the previous row's {last_time!r} (the log must be sorted by time)")
            continue
        if group and time != group[0][1][0]:
            close_group()
        if any(r[1] == uav for _, r in group):
            bad(i, f"UAV {int(uav)} appears twice in the emission at time {time!r}")
            continue
        group.append((i, (time, int(uav), lat, lon, alt, toa, ref, sig)))
        last_time = time
    close_group()
    if not log.emissions:
        raise LogError(
            f"{origin}: no emission with TOAs from at least two UAVs"
            + (f" ({log.skipped} bad rows skipped)" if log.skipped else "")
        )
    return log


@dataclass(frozen=True)
class Located:
    """The EKF's result over a log, in the local frame."""

    mean: np.ndarray  # (2,) m
    cov: np.ndarray  # (2, 2) m^2
    track_geodetic: dict[int, np.ndarray]  # UAV id -> (L, 3) lat, lon [deg], alt [m]
    emissions: int
    # The emissions the estimator took in (not impossible, rejected by the gate or degenerate),
    # and every emission that is physically possible (for the batch MAP), in the local frame.
    used: fit.TdoaHistory = field(repr=False)
    possible: fit.TdoaHistory = field(repr=False)
    impossible_lines: list[int]  # file lines of the impossible emissions' first rows
    # per emission of the log, in order: did the estimator take it in (as `used`)?
    used_mask: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=bool), repr=False)

    @property
    def impossible(self) -> int:
        """Emissions whose TOAs are physically impossible (never used)."""
        return len(self.impossible_lines)

    @property
    def estimate_fit(self) -> fit.Fit:
        """The goodness of fit of the estimate to the emissions it took in (fit.fit_of)."""
        return fit.fit_of(self.mean, self.used.batches())


def locate(
    log: FlightLog,
    origin: geodesy.Origin,
    prior_mean: np.ndarray,
    prior_cov: np.ndarray,
    sigma_toa: float,
    c: float = tdoa.SPEED_OF_LIGHT,
    emitter_altitude: float = 0.0,
    process_noise: float | TransitionModel = 0.0,
    estimator: str = estimators.DEFAULT_ESTIMATOR,
    params: estimators.EstimatorParams | None = None,
    gate: float | None = None,
    seed: int = 0,
    gate_patience: int = 5,
    progress: Callable[[int], None] | None = None,
    first_dt: float = 1.0,
    model: MeasurementModel | None = None,
    height: HeightPrior | None = None,
    bias: PositionErrors | None = None,
) -> Located:
    """Run the estimator (M = 1; estimators.DEFAULT_ESTIMATOR by default, else a name in estimators.ESTIMATORS with
    its `params`, the chi-square `gate` probability or None with `gate_patience`, and `seed`
    for the particle filter's stream of run 0) over the log's emissions in time order.

    Each emission: the prediction over the time since the previous emission (first_dt [s] before the
    first) by the transition `process_noise` (a float: RandomWalk(process_noise [m^2/s]), P^- = P + Q(dt)),
    then the update with z_j = c (toa_ref - toa_j)
    from the UAVs that heard it at their fixes converted to the local frame
    (x east, y north, altitude = up), R = (c sigma_toa)^2 (I + 1 1^T) of that size; an
    emission whose z is physically impossible (the model's `impossible`) is not used, and counted.
    `model` is the measurement model of the whole fleet (N UAVs) a scenario configures (sim.Problem's
    filter model: range-dependent noise, position errors, calibration against a reference emitter,
    whose TOAs the log's reference_toa column must then give); each emission takes the model of the
    UAVs that heard it at their fixes' altitudes (models.report, as `run` and `plan` do); None: the
    plain TDOA model of sigma_toa, emitter_altitude and c (then those arguments are its; else the
    model's). `height`: the emitter's height unknown with this prior, the estimator run as a bank over
    height nodes (estimators.height, as `run` does); None: the height known. `bias`: the UAVs' GNSS
    errors whose Gauss-Markov bias the estimator carries as states (estimators.gnss_bias, as `run` does;
    each emission's update has the biases of the UAVs that heard it, the others' decay between emissions
    over the real time); None: no bias states.
    prior_mean (2,) [m] and prior_cov (2, 2) [m^2] are in the frame of `origin`;
    emitter_altitude is the emitter's up coordinate [m]. `progress(1)` is called after each emission.
    Raises LogError (one line, saying why) when the estimator took in no emission: its estimate
    would be the prior's, located from nothing.
    """
    filt = estimators.get_estimator(estimator)
    params = params or filt.params()
    if bias is not None:  # the scenario refuses a bias with an unknown height or a particle filter
        filt = with_gnss_bias(filt, bias.bias_std, bias.bias_tau, bias.std**2)
    if height is not None:
        filt = height_bank(filt, height)
    if model is None:
        n_uav = max(int(e.uav[-1]) for e in log.emissions)
        model = tdoa.TdoaModel(np.zeros(n_uav), sigma_toa, emitter_altitude, c)
    elif model.calibrated and not log.has_reference:
        raise LogError(
            "the scenario calibrates the receivers' clocks against its [reference] emitter: the log "
            "needs a reference_toa column (the reference's TOAs)"
        )
    prior_mean, prior_cov = np.asarray(prior_mean, dtype=float), np.asarray(prior_cov, dtype=float)
    state = filt.init(prior_mean, prior_cov, np.array([0]), seed, params)
    gating = estimators.Gate.make(gate, gate_patience, prior_mean, prior_cov, 1)
    geo: dict[int, list] = {}
    used = fit.TdoaHistory(sigma_toa, emitter_altitude, c, model)  # R as the filter has it
    possible = fit.TdoaHistory(sigma_toa, emitter_altitude, c, model)
    impossible: list[int] = []
    taken: list[bool] = []
    rejected = degenerate = 0
    transition = process_noise if isinstance(process_noise, TransitionModel) else RandomWalk(process_noise)
    last_time = None
    # every fix converted at once (element by element, as one emission's at a time), then split per emission
    ends = np.cumsum([len(e.uav) for e in log.emissions])[:-1]
    local = [np.split(v, ends) for v in geodesy.to_local(*log.fixes(), origin)]
    for e, x, y, z in zip(log.emissions, *local):
        # the UAVs that heard it (the lowest id the reference), at their fixes and heights: the model of them
        ref = None if e.reference_toa is None else e.reference_toa[None]
        report = SensorReport(np.stack([x, y], axis=-1)[None], e.toa[None], z, ref, sensors=e.uav - 1)
        meas = measurement(model, report)
        if e.sigma_toa is not None:  # each row's own sigma: R of this emission from them
            meas = meas._replace(model=_row_sigma_model(meas.model, e.sigma_toa[np.isin(e.uav - 1, meas.sensors)]))
        state = filt.predict(state, transition, first_dt if last_time is None else e.time - last_time, params)
        last_time = e.time
        upd = gating.update(filt, state, meas.z, meas.s, heard_model(meas, bias), params)
        state = upd.state
        if upd.impossible[0]:
            impossible.append(e.line)
        else:
            possible.add(*meas.record())
            if not (upd.rejected[0] or upd.degenerate[0]):
                used.add(*meas.record())
        taken.append(not (upd.impossible[0] or upd.rejected[0] or upd.degenerate[0]))
        rejected += bool(upd.rejected[0] and not upd.impossible[0])
        degenerate += bool(upd.degenerate[0] and not (upd.impossible[0] or upd.rejected[0]))
        for j, uid in enumerate(e.uav):
            geo.setdefault(int(uid), []).append((e.lat[j], e.lon[j], e.alt[j]))
        if progress is not None:
            progress(1)
    if not any(taken):
        raise LogError(_no_usable_emission(len(log.emissions), len(impossible), rejected, degenerate))
    mean, cov = filt.moments(state)
    return Located(
        mean=mean[0],
        cov=cov[0],
        track_geodetic={k: np.array(v) for k, v in sorted(geo.items())},
        emissions=len(log.emissions),
        used=used,
        possible=possible,
        impossible_lines=impossible,
        used_mask=np.array(taken, dtype=bool),
    )


def _row_sigma_model(model: MeasurementModel, sigmas: np.ndarray) -> MeasurementModel:
    """The plain TDOA model of one emission's UAVs with each one's own sigma_toa (N,) [s] in R."""
    if type(model) is not tdoa.TdoaModel:
        raise LogError(
            "the log's sigma_toa column (each row's own TOA sigma) needs the plain TDOA model; the "
            f"scenario's measurement model is {type(model).__name__} (range-dependent noise, position "
            "errors or a reference emitter): drop the column or those scenario keys"
        )
    assert isinstance(model, tdoa.TdoaModel)
    return tdoa.RowSigmaTdoaModel(model.altitudes, model.sigma_toa, model.emitter_altitude, model.c, sigmas)


class ScenarioFilter(NamedTuple):
    """What a scenario configures for `locate`'s filter (flightlog.locate's arguments of the same names)."""

    model: MeasurementModel  # of the whole fleet
    height: HeightPrior | None  # the prior of an unknown emitter height; None: known
    bias: PositionErrors | None  # the GNSS errors whose bias the filter carries as states; None: none


def scenario_model(
    sc: Scenario, sigma_toa: float | None = None, emitter_altitude: float | None = None
) -> ScenarioFilter:
    """The measurement model of the whole fleet that scenario `sc` configures for its filter (as `run`
    and `plan` build it: range-dependent noise, UAV position errors, calibration against the
    [reference], the emitter at the prior's height), the prior of an unknown emitter height and the
    GNSS errors whose bias the filter carries as states, for `locate`. sigma_toa [s] and emitter_altitude [m, local up] replace the scenario's
    (the command line's overrides; the altitude also the height prior's mean)."""
    if sigma_toa is not None:
        sc = sc.model_copy(update={"measurement": sc.measurement.model_copy(update={"sigma_toa": sigma_toa})})
    if emitter_altitude is not None:
        prior = sc.prior if sc.prior.altitude is None else sc.prior.model_copy(update={"altitude": emitter_altitude})
        sc = sc.model_copy(
            update={"emitter": sc.emitter.model_copy(update={"altitude": emitter_altitude}), "prior": prior}
        )
    problem = problem_from_scenario(sc, truth=False)
    est = problem.estimation
    return ScenarioFilter(est.model_of(problem.world), est.height, est.bias)


def _no_usable_emission(emissions: int, impossible: int, rejected: int, degenerate: int) -> str:
    if impossible == emissions:
        return (
            f"no usable emission: all {emissions} have physically impossible TOAs (a range difference beyond "
            "the distance between the UAVs: one UAV's fixes given for two? TOAs in the wrong unit?)"
        )
    parts = [
        f"{n} {what}"
        for n, what in (
            (impossible, "have physically impossible TOAs"),
            (rejected, "were rejected by the gate"),
            (degenerate, "made the estimator degenerate"),
        )
        if n
    ]
    return f"no usable emission: of {emissions}, {', '.join(parts)}"


def locate_batch(res: Located, prior_mean: np.ndarray, prior_cov: np.ndarray) -> map_fit.BatchMap:
    """The batch MAP (estimators.map_fit) of the prior N(prior_mean (2,), prior_cov (2, 2)) [m, m^2]
    and every physically possible emission of `res` (the gate's rejections included: it checks
    the filter, whose gate judged them), started from the filter's estimate among others."""
    return map_fit.batch_map(prior_mean, prior_cov, res.possible.batches(), starts=res.mean[None])


def centroid(log: FlightLog, origin: geodesy.Origin) -> np.ndarray:
    """Mean local position (2,) [m] of every fix in the log."""
    x, y, _ = geodesy.to_local(*log.fixes(), origin)
    return np.array([x.mean(), y.mean()])


def summary(res: Located, origin: geodesy.Origin, emitter_altitude: float = 0.0) -> tuple[dict, np.ndarray]:
    """The estimate in latitude/longitude with its 95 % ellipse, and the ellipse's ring.

    -> ({"estimate": {lat, lon, x, y}, "covariance", "ellipse95": {semi_major, semi_minor [m],
    orientation_deg (of the major axis, counter-clockwise from east), bearing_deg (the same
    axis as a compass bearing, 0..180)}, "fit": {chi2, dof, p_value} (of the estimate to the
    emissions it took in)}, ring (P, 2) lat, lon [deg], closed, counter-clockwise).
    """
    latlon, ring = geodesy.estimate_latlon(res.mean, res.cov, emitter_altitude, origin)
    lat, lon = (float(v) for v in latlon)
    report = estimate_summary(res.mean, res.cov)
    report["estimate"] = {"lat": lat, "lon": lon, **report["estimate"]}
    report["fit"] = fit_summary(res.estimate_fit)
    return report, ring


def batch_summary(bmap: map_fit.BatchMap, origin: geodesy.Origin, emitter_altitude: float = 0.0) -> dict:
    """locate.json's "batch_map": {lat, lon [deg], x, y [m], covariance [m^2], ellipse95 (as the
    estimate's), cost (the MAP cost f), fit (fit_summary of its goodness of fit)}."""
    lat, lon = (float(v) for v in geodesy.xy_to_latlon(bmap.mean, emitter_altitude, origin))
    report = estimate_summary(bmap.mean, bmap.cov)
    return {
        "lat": lat,
        "lon": lon,
        **report["estimate"],
        "covariance": report["covariance"],
        "ellipse95": report["ellipse95"],
        "cost": bmap.cost,
        "fit": fit_summary(bmap.fit),
    }


def fit_warning(res: Located, bmap: map_fit.BatchMap | None = None) -> str | None:
    """One line when the estimate does not fit the emissions it took in (p < fit.FIT_WARNING_P),
    naming what may be wrong and where the batch MAP is; None when it fits."""
    est_fit = res.estimate_fit
    if not fit.poor_fit(est_fit):
        return None
    text = (
        f"the data do not fit the model at the estimate ({fit_text(est_fit)} < {fit.FIT_WARNING_P:g}): "
        "check sigma_toa, the TOAs (a clock offset?) and the fixes, or the estimate is on a wrong mode"
    )
    if bmap is not None:
        away = float(np.linalg.norm(bmap.mean - res.mean))
        fits = "fits" if not fit.poor_fit(bmap.fit) else "does not fit either"
        text += f"; the batch MAP, {away:.1f} m away, {fits} (p = {float(bmap.fit.p_value):.2g})"
    return text
