"""From what the sensors report to a measurement and its model: the one path that the simulation
(sim.loop), `plan` and `fly` (flight.plan_engine) and `locate` (flight.flightlog) take.

A report of one emission, batched over M runs, is where the sensors were (as they report it), their
raw readings (for TDOA: TOAs [s], any common epoch; NaN: a sensor that heard nothing), their
reported altitudes and position variances where they report them, and the reference emitter's
readings. `measurement(model, report)` takes the sensors that heard (and, for a calibrated model,
heard the reference too), gives the model of those sensors at the reported altitudes with the
reported position variances, forms z from the readings (the model's `from_readings`) and, for a
calibrated model, calibrates it against the reference's (`calibrate`). Everything that differs
between models is asked of the model (models.base); nothing here reads a model's class.

The simulation forms z itself from the truth (the model's `measure`, which keeps its rounding):
it reports `measured` (and `measured_reference`) instead of readings.

Shapes: M runs, N sensors of the model, n of them in the report (`sensors`), m the size of z.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from foxhunt.models.base import MeasurementModel


class ReportError(ValueError):
    """A report that gives no measurement; `field` says why: "reference" (a calibrated model without the
    reference's readings), "reference_sensors" (too few sensors heard both emitters), "sensors" (too few
    sensors heard)."""

    def __init__(self, field: str, message: str):
        super().__init__(message)
        self.field = field


class SensorReport(NamedTuple):
    """What the sensors report of one emission, batched over M runs (runs first)."""

    positions: np.ndarray  # (M, n, 2) [m], where they were at reception, as reported
    readings: np.ndarray | None = None  # (M, n) raw readings (TDOA: TOAs [s]), NaN: not heard; or `measured`
    altitudes: np.ndarray | None = None  # (n,) [m] as reported; None: the model's
    reference: np.ndarray | None = None  # (M, n) the reference emitter's readings (a calibrated model), NaN: none
    position_var: np.ndarray | None = None  # (n,) [m^2] reported per-axis position variances; None: the model's
    sensors: np.ndarray | None = None  # (n,) indices into the model's N sensors, increasing; None: all N
    measured: np.ndarray | None = None  # (M, N-1): z already formed from every sensor (the simulation)
    measured_reference: np.ndarray | None = None  # (M, N-1): the reference's z, as measured


class Measurement(NamedTuple):
    """A measurement ready for an update: z of the sensors that heard, where they were and their model."""

    z: np.ndarray  # (M, m) (calibrated for a calibrated model)
    s: np.ndarray  # (M, n', 2) [m], the positions of the sensors that heard
    model: MeasurementModel  # of those sensors, at the reported altitudes and position variances
    sensors: np.ndarray  # (n',) their indices into the full model's sensors
    altitudes: np.ndarray | None  # (n',) [m] their reported altitudes, None: the model's

    def record(self) -> tuple:
        """(z (m,), s (n', 2), altitudes (n',), position variances (n',) or None) of run 0: what
        estimators.fit.TdoaHistory keeps of a measurement taken in."""
        var = self.model.position_variance()
        var = None if var is None else np.broadcast_to(var, self.sensors.shape)
        return self.z[0], self.s[0], self.altitudes, var


def measurement(model: MeasurementModel, report: SensorReport) -> Measurement:
    """The measurement of `report` with the full sensor set's `model` (module doc). Raises ReportError
    when no measurement can be formed: a calibrated model without the reference's readings, or fewer
    sensors with readings than a measurement needs."""
    n_full = model.n_sensors
    idx = np.arange(n_full) if report.sensors is None else np.asarray(report.sensors, dtype=int)
    keep = np.ones(len(idx), dtype=bool)
    if report.readings is not None:
        keep &= np.all(np.isfinite(report.readings), axis=0)
    if model.calibrated:
        if report.reference is None and report.measured_reference is None:
            raise ReportError(
                "reference",
                "needed with the readings: the model calibrates the receivers' clocks against a reference emitter",
            )
        if report.reference is not None:
            keep &= np.all(np.isfinite(report.reference), axis=0)
    whole = bool(keep.all()) and len(idx) == n_full  # every sensor, in order: the model as it is
    heard = idx if whole else idx[keep]
    sub = model if whole else model.sensors(heard)
    if sub.dim < 1:
        if model.calibrated and report.reference is not None:
            raise ReportError(
                "reference_sensors", "need readings of both emitters from enough sensors for a measurement"
            )
        raise ReportError("sensors", "need readings from enough sensors for a measurement")
    alt = None if report.altitudes is None else np.asarray(report.altitudes, dtype=float)[..., keep]
    if alt is not None:
        sub = sub.at_altitudes(alt)
    if report.position_var is not None:
        sub = sub.with_position_var(np.asarray(report.position_var, dtype=float)[keep])
    s = report.positions if bool(keep.all()) else report.positions[..., keep, :]
    if report.measured is not None:
        z = report.measured
    else:
        assert report.readings is not None, "a report has readings or a measurement"
        z = sub.from_readings(report.readings if bool(keep.all()) else report.readings[..., keep])
    if sub.calibrated:
        if report.measured_reference is not None:
            z_ref = report.measured_reference
        else:
            assert report.reference is not None
            z_ref = sub.from_readings(report.reference if bool(keep.all()) else report.reference[..., keep])
        z = sub.calibrate(z, z_ref, s)
    return Measurement(z, s, sub, heard, alt)
