"""Scenario files (SPEC section 6): TOML, validated with pydantic.

`load_scenario(source)` takes a path or the name of a built-in scenario and
returns a validated `Scenario`, or raises `ScenarioError` with one line that
names the file and the key (or line) at fault.
"""

from __future__ import annotations

import json
import math
import re
import tomllib
import unicodedata
from collections.abc import Mapping
from importlib import resources
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any, Literal

import numpy as np
from pydantic import (
    AfterValidator,
    BaseModel,
    BeforeValidator,
    ConfigDict,
    Field,
    ValidationError,
    create_model,
    field_validator,
    model_validator,
)

from foxhunt import geodesy
from foxhunt.estimators import DEFAULT_ESTIMATOR, ESTIMATORS, EstimatorParams, get_estimator
from foxhunt.estimators.gnss_bias import BIAS_ESTIMATORS
from foxhunt.models.tdoa import SPEED_OF_LIGHT
from foxhunt.planning.criteria import get_criterion
from foxhunt.planning.planners import PlannerOptions, get_planner

MAX_STEPS = 10_000_000  # a larger K is a typo, not a study
# Sizes: beyond them an input is a mistake (a pasted file, a generator gone wrong), and taking it
# whole would cost memory and time out of all proportion (a megabyte name titles every plot).
MAX_FILE_BYTES = 10 * 2**20  # a scenario (or sweep) file; the built-in ones are 2 kB
MAX_NAME = 200  # characters of [scenario] name
MAX_CHOICE = 64  # characters of a planner, criterion or estimator name (the known ones are short)
MAX_UAVS = 100  # [[uav]] tables
MAX_NO_FLY = 1000  # [constraints] no_fly circles
ECHO = 80  # characters of a bad value (or odd key) quoted in an error


class ScenarioError(ValueError):
    """Bad scenario input; the message is one line naming the file and key."""


def cut(text: str, limit: int = ECHO) -> str:
    """text for an error message: whole up to `limit` characters, else its first `limit` and its length."""
    return text if len(text) <= limit else f"{text[:limit]}... ({len(text)} characters)"


def echo(v: Any) -> str:
    """repr(v) for an error message, cut to ECHO characters (a bad value may be megabytes)."""
    if isinstance(v, str) and len(v) > ECHO:  # not repr of the whole first
        return f"{v[:ECHO]!r}... ({len(v)} characters)"
    try:
        text = repr(v)
    except ValueError:  # an integer past Python's limit on digits
        text = f"<{type(v).__name__}>"
    return cut(text)


def quote_key(key: str) -> str:
    """A key as an error names it: bare when plain, else JSON-quoted (one line), cut to ECHO characters."""
    if re.fullmatch(r"[A-Za-z0-9_-]+", key) and len(key) <= ECHO:
        return key
    return json.dumps(key) if len(key) <= ECHO else f"{json.dumps(key[:ECHO])}... ({len(key)} characters)"


def read_bounded(path: Path, what: str, error: type[ValueError]) -> str:
    """The UTF-8 text of a user's file of at most MAX_FILE_BYTES; `error` (one line naming the path) if
    it is larger or cannot be read. Reads at most one byte past the limit, whatever the file's size."""
    try:
        with open(path, "rb") as f:
            data = f.read(MAX_FILE_BYTES + 1)
        if len(data) > MAX_FILE_BYTES:
            raise error(f"{path}: larger than {MAX_FILE_BYTES // 2**20} MiB: not a {what} file")
        return data.decode("utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise error(f"{path}: cannot read: {exc}") from None


def _one_line_text(v: str) -> str:
    """An after-validator: no control characters (newlines, tabs, escapes) or line separators."""
    bad = next((c for c in v if unicodedata.category(c) in ("Cc", "Zl", "Zp")), None)
    if bad is not None:
        raise ValueError(
            f"must not contain control characters or line breaks, got {echo(bad)} at position {v.index(bad)}"
        )
    return v


Name = Annotated[str, Field(max_length=MAX_NAME), AfterValidator(_one_line_text)]
Choice = Annotated[str, Field(max_length=MAX_CHOICE)]  # checked against the registry by the table's validator


def _exactly_two(what: str):
    """A before-validator: a list of exactly two `what`, with a message saying so."""

    def check(v: Any) -> Any:
        if not isinstance(v, list) or len(v) != 2:
            raise ValueError(f"must be {what}, got {echo(v)}")
        return v

    return BeforeValidator(check)


# Physically sensible ranges: beyond them the numbers mean a typo (or a unit slip), and the
# numerics would overflow or lose every digit long before the model stops making sense.
MAX_DISTANCE = 1e7  # m: positions, distances and standard deviations (a quarter of the Earth's circumference)
MAX_ALTITUDE = 1e5  # m: altitudes above (or below) the origin
SIGMA_TOA_RANGE = (1e-12, 1e-3)  # s: 0.3 mm to 300 km of range noise
PROPAGATION_SPEED_RANGE = (1.0, 1e9)  # m/s: sound in water or air to beyond light in vacuum
MAX_SPEED = 1e3  # m/s: UAV speed
MAX_ACCELERATION = 100.0  # m/s^2: an emitter's acceleration std (10 g)
MIN_TURN_RATE = 1e-3  # deg/s: a turn radius of 2 300 km at 40 m/s
MIN_STD = 1e-2  # m: prior standard deviation (and sqrt of a covariance eigenvalue)
MAX_DELAY = 1.0  # s: outlier delay (300 000 km of excess path)
MAX_PROCESS_NOISE = MAX_DISTANCE**2  # m^2/s
MIN_RANGE_NOISE = 1e-4  # m: c sigma_toa; below it the rounding of 10 km ranges is no longer small beside it
DEFAULT_REFERENCE_RANGE = 1000.0  # m: [measurement] reference_range where absent
MAX_PATH_LOSS_EXPONENT = 10.0  # 1: free space is 2, ground propagation about 4
MAX_POSITION_STD = 1e4  # m: a GNSS error std beyond it is a unit slip
MAX_CLOCK_OFFSET = 1e-3  # s: a receiver clock offset std beyond it (300 km of range) is a unit slip
DEFAULT_HEIGHT_NODES = 41  # [estimator] height_nodes where absent (estimators.height.DEFAULT_NODES)
MAX_PRIOR_TO_NOISE = 1e6  # prior std / (c sigma_toa): a larger contraction breaks the filters in double precision

Coord = Annotated[float, Field(ge=-MAX_DISTANCE, le=MAX_DISTANCE)]
Vec2 = Annotated[list[Coord], _exactly_two("two numbers [x, y]")]
Mat2 = Annotated[
    list[Annotated[list[float], _exactly_two("two numbers [x, y]")]], _exactly_two("two rows [[.., ..], [.., ..]]")
]
PosFloat = Annotated[float, Field(gt=0)]
NonNegFloat = Annotated[float, Field(ge=0)]
Distance = Annotated[float, Field(ge=0, le=MAX_DISTANCE)]
PosDistance = Annotated[float, Field(gt=0, le=MAX_DISTANCE)]
Altitude = Annotated[float, Field(ge=-MAX_ALTITUDE, le=MAX_ALTITUDE)]


class StrictModel(BaseModel):
    """Strict, frozen, unknown keys forbidden, no NaN or inf: the base of every scenario table (and of sweep files).

    Each key's attribute docstring is its description (`use_attribute_docstrings`): its unit in
    brackets first, where it has one, then its meaning. The reference of the scenario file
    (docs/reference/scenario.md) is generated from them and the keys' bounds and defaults.
    """

    model_config = ConfigDict(
        extra="forbid", strict=True, allow_inf_nan=False, frozen=True, use_attribute_docstrings=True
    )


def _check_latlon(v: Any) -> Any:
    finite_pair = (
        isinstance(v, list) and len(v) == 2 and all(isinstance(a, (int, float)) and math.isfinite(a) for a in v)
    )
    if finite_pair and not (-90.0 <= v[0] <= 90.0 and -180.0 <= v[1] <= 180.0):
        raise ValueError(
            f"must be [latitude, longitude] with latitude in [-90, 90] and longitude in [-180, 180] degrees, got {echo(v)}"
        )
    return v


LatLon = Annotated[
    list[float], _exactly_two("two numbers [latitude, longitude] in degrees"), BeforeValidator(_check_latlon)
]


class Origin(StrictModel):
    """The local frame's origin (WGS-84): x east, y north, up at this point (see geodesy.py)."""

    latitude: Annotated[float, Field(ge=-90, le=90)]  # deg
    """[deg] -90..90."""
    longitude: Annotated[float, Field(ge=-180, le=180)]  # deg
    """[deg] -180..180."""
    altitude: Altitude = 0.0  # m above the WGS-84 ellipsoid
    """[m] Above the WGS-84 ellipsoid (a GPS height), not above sea level: a map height + the geoid undulation N."""

    def frame(self) -> geodesy.Origin:
        return geodesy.Origin(self.latitude, self.longitude, self.altitude)


class Emitter(StrictModel):
    position: Vec2  # m, the truth
    """[m] `[x, y]`, the truth."""
    altitude: Altitude = 0.0  # m
    """[m] The truth's height above the origin; known to the filter unless [prior] altitude_std > 0."""
    latlon: LatLon | None = None  # deg, instead of position (needs [origin])
    """[deg] `[latitude, longitude]` instead of position (needs [origin])."""
    motion: Literal["static", "constant_velocity"] = "static"
    """`"static"` (the paper's) or `"constant_velocity"`: the emitter moves, its velocity changed by a random
    acceleration held over each step (acceleration_std); the filters then estimate [x, y, vx, vy]."""
    velocity: Vec2 | None = None  # m/s
    """[m/s] `[vx, vy]`, the truth's velocity at the start (motion = "constant_velocity"; absent: [0, 0])."""
    acceleration_std: Annotated[float, Field(ge=0, le=MAX_ACCELERATION)] = 0.0  # m/s^2
    """[m/s^2] The std per axis of the acceleration drawn per run and step and held over the step
    (Q = sigma_a^2 G G^T, G = [T^2/2 I; T I]); 0: the velocity stays (motion = "constant_velocity")."""

    @model_validator(mode="after")
    def _static_has_no_velocity(self) -> Emitter:
        if self.motion == "static":
            for key, unset in (("velocity", self.velocity is None), ("acceleration_std", self.acceleration_std == 0.0)):
                if not unset:
                    raise ValueError(f'{key}: only for a moving emitter; set motion = "constant_velocity"')
        return self


class Prior(StrictModel):
    mean: Vec2  # m
    """[m] `[x, y]`, the prior's mean."""
    latlon: LatLon | None = None  # deg, instead of mean (needs [origin])
    """[deg] `[latitude, longitude]` instead of mean (needs [origin]); at the emitter's altitude."""
    std: Annotated[float, Field(ge=MIN_STD, le=MAX_DISTANCE)] | None = None  # m, covariance std^2 I
    """[m] The prior N(mean, std^2 I); give exactly one of std and covariance."""
    covariance: Mat2 | None = None  # m^2
    """[m^2] `[[.., ..], [.., ..]]`, symmetric positive definite, eigenvalues in [1e-4, 1e14] m^2; instead of std."""
    # The emitter's height (estimators.height): its prior mean (absent: [emitter] altitude, the
    # height known) and std (absent or 0: known, the filter's height is `altitude`; > 0: a bank over it)
    altitude: Altitude | None = None  # m
    """[m] The emitter height the filter is told, the prior's mean (absent: [emitter] altitude)."""
    altitude_std: Annotated[float, Field(ge=0, le=MAX_ALTITUDE)] = 0.0  # m
    """[m] > 0: the height unknown, N(altitude, altitude_std^2); 0: known."""
    velocity: Vec2 | None = None  # m/s
    """[m/s] `[vx, vy]`, the prior's mean velocity of a moving emitter (absent: [0, 0])."""
    velocity_std: Annotated[float, Field(ge=0, le=MAX_SPEED)] = 0.0  # m/s
    """[m/s] The prior's velocity std per axis, N(velocity, velocity_std^2 I) independent of the
    position; 0: the velocity is known (a moving emitter)."""

    @model_validator(mode="after")
    def _one_of(self) -> Prior:
        if (self.std is None) == (self.covariance is None):
            raise ValueError("give exactly one of 'std' and 'covariance'")
        if self.covariance is not None:
            c = np.array(self.covariance)
            if c[0, 1] != c[1, 0]:
                raise ValueError("covariance: must be symmetric")
            lam = np.linalg.eigvalsh(c)  # no det: it overflows for entries near 1e300
            if not lam[0] > 0:
                raise ValueError("covariance: must be positive definite")
            if not (lam[0] >= MIN_STD**2 and lam[-1] <= MAX_DISTANCE**2):
                raise ValueError(
                    f"covariance: eigenvalues must lie in [{MIN_STD**2:g}, {MAX_DISTANCE**2:g}] m^2, got {lam[0]:g}, {lam[-1]:g}"
                )
        return self

    def matrix(self) -> np.ndarray:
        if self.covariance is not None:
            return np.array(self.covariance, dtype=float)
        assert self.std is not None  # _one_of: std or covariance
        return self.std**2 * np.eye(2)


class Measurement(StrictModel):
    sigma_toa: Annotated[float, Field(ge=SIGMA_TOA_RANGE[0], le=SIGMA_TOA_RANGE[1])]  # s
    """[s] TOA noise per UAV."""
    # Outliers (multipath / NLOS): each TOA is independently late by outlier_delay with
    # probability outlier_fraction (drawn from run m's stream SeedSequence(seed, spawn_key=(m, 2))).
    outlier_fraction: Annotated[float, Field(ge=0, le=1)] = 0.0
    """Each TOA independently arrives late (multipath, NLOS) with this probability."""
    outlier_delay: Annotated[float, Field(ge=0, le=MAX_DELAY)] = 0.0  # s; 300 m of excess path is 300 / c = 1.0007e-6 s
    """[s] ... by this much; 300 m of excess path is 300 / c = 1.0007e-6 s."""
    # Range-dependent TOA noise (models.noisy_tdoa): sigma_i = sigma_toa (r_i / reference_range)^(n/2),
    # n = path_loss_exponent (SNR ~ r^-n); absent = sigma_toa at every range. reference_range (absent:
    # DEFAULT_REFERENCE_RANGE) has no effect without path_loss_exponent (as outlier_delay without outlier_fraction).
    reference_range: PosDistance | None = None  # m, where the TOA noise is sigma_toa
    """[m] Where the TOA noise is sigma_toa (absent: 1000 m; no effect without path_loss_exponent)."""
    path_loss_exponent: Annotated[float, Field(ge=0, le=MAX_PATH_LOSS_EXPONENT)] | None = None  # 1
    """n: range-dependent TOA noise sigma_toa (r / reference_range)^(n/2), SNR ~ r^-n (absent: sigma_toa at every range)."""
    # Receiver clock offsets (sim.sensor_errors): every receiver's clock is off by a constant drawn
    # per run, N(0, clock_offset_std^2), plus a random walk of clock_drift_std [s/sqrt(s)]; absent = 0.
    clock_offset_std: Annotated[float, Field(ge=0, le=MAX_CLOCK_OFFSET)] = 0.0  # s
    """[s] Each receiver's clock offset, constant over a run, drawn per run; needs [reference] (or [estimator] model_clock_offsets = false)."""
    clock_drift_std: Annotated[float, Field(ge=0, le=MAX_CLOCK_OFFSET)] = 0.0  # s/sqrt(s)
    """[s/sqrt(s)] Plus a random walk of this std; needs [reference] as clock_offset_std does."""

    @property
    def clock_offsets(self) -> bool:
        return self.clock_offset_std > 0.0 or self.clock_drift_std > 0.0

    @property
    def range_dependent(self) -> bool:
        return self.path_loss_exponent is not None

    @property
    def reference_range_m(self) -> float:
        """reference_range [m], DEFAULT_REFERENCE_RANGE where absent."""
        return DEFAULT_REFERENCE_RANGE if self.reference_range is None else self.reference_range


class Reference(StrictModel):
    """A reference emitter at a known position whose signal every UAV also receives (it
    calibrates the receivers' clock offsets, models.noisy_tdoa.CalibratedTdoaModel)."""

    position: Vec2  # m
    """[m] `[x, y]` of the reference emitter."""
    altitude: Altitude = 0.0  # m, as the emitter's
    """[m] Above the origin, as the emitter's."""
    sigma_toa: Annotated[float, Field(ge=SIGMA_TOA_RANGE[0], le=SIGMA_TOA_RANGE[1])] | None = (
        None  # s; absent: [measurement]'s
    )
    """[s] Its TOA error (absent: [measurement]'s)."""


class Uav(StrictModel):
    position: Vec2  # m
    """[m] `[x, y]` at the start."""
    altitude: Altitude = 0.0  # m
    """[m] Above the origin (local up)."""
    latlon: LatLon | None = None  # deg, instead of position (needs [origin])
    """[deg] `[latitude, longitude]` instead of position (needs [origin])."""
    heading: float = 90.0  # deg, counter-clockwise from east
    """[deg] Counter-clockwise from east."""
    speed: Annotated[float, Field(gt=0, le=MAX_SPEED)] = 40.0  # m/s
    """[m/s] Ground speed."""
    max_turn_rate: Annotated[float, Field(ge=MIN_TURN_RATE, le=360)] = 6.0  # deg/s
    """[deg/s] The tightest turn."""
    # GNSS error of the reported horizontal position (sim.sensor_errors), per axis: white per step,
    # plus a first-order Gauss-Markov bias of stationary std position_bias_std and time constant position_bias_tau
    position_std: Annotated[float, Field(ge=0, le=MAX_POSITION_STD)] = 0.0  # m
    """[m] GNSS error of the reported position per horizontal axis, white per step."""
    position_bias_std: Annotated[float, Field(ge=0, le=MAX_POSITION_STD)] = 0.0  # m
    """[m] Plus a first-order Gauss-Markov bias of this stationary std ..."""
    position_bias_tau: PosFloat | None = None  # s (needed with position_bias_std > 0)
    """[s] ... and this time constant (needed with position_bias_std > 0)."""

    @model_validator(mode="after")
    def _bias_needs_tau(self) -> Uav:
        if self.position_bias_std > 0 and self.position_bias_tau is None:
            raise ValueError("position_bias_tau: needed with position_bias_std > 0 (the bias's time constant, s)")
        return self


class NoFly(StrictModel):
    center: Vec2  # m
    """[m] `[x, y]`."""
    radius: PosDistance  # m
    """[m] The circle's radius."""


class ConstraintsCfg(StrictModel):
    standoff: Distance | None = None  # m
    """[m] Horizontal distance from the current estimate."""
    min_separation: Distance | None = None  # m
    """[m] Between any two UAVs."""
    max_separation: PosDistance | None = None  # m
    """[m] The data link's range; more than min_separation."""
    no_fly: Annotated[list[NoFly], Field(max_length=MAX_NO_FLY)] = []
    """[m] Circles, each { center = `[x, y]`, radius = r }; at most 1000."""
    area: Annotated[list[Vec2], _exactly_two("two rows [[.., ..], [.., ..]]")] | None = (
        None  # [[xmin, ymin], [xmax, ymax]] m
    )
    """[m] `[[xmin, ymin], [xmax, ymax]]`: the box the UAVs stay in."""

    @model_validator(mode="after")
    def _consistent(self) -> ConstraintsCfg:
        lo, hi = self.min_separation, self.max_separation
        if lo is not None and hi is not None and hi <= lo:
            raise ValueError("max_separation: must exceed min_separation")
        if self.area is not None:
            (x0, y0), (x1, y1) = self.area
            if not (x0 < x1 and y0 < y1):
                raise ValueError("area: must be [[xmin, ymin], [xmax, ymax]] with xmin < xmax, ymin < ymax")
        return self


class PlannerCfg(StrictModel):
    method: Choice = "gradient"
    """The planner: gradient is the paper's method (docs/planners.md compares them; clairvoyant, told the true emitter position, is a limit for simulation only)."""
    criterion: Choice = "D"
    """The criterion of the predicted covariance: determinant, trace or largest eigenvalue."""
    grid: Annotated[int, Field(ge=3, le=1001)] = PlannerOptions.grid  # search: headings per turn arc (odd)
    """search: headings per turn arc, odd (joint G x G pairs for 2 UAVs)."""
    sweeps: Annotated[int, Field(ge=1, le=100)] = PlannerOptions.sweeps  # search, N > 2: coordinate-wise passes
    """search, 3+ UAVs: coordinate-wise passes over the UAVs."""
    horizon: Annotated[int, Field(ge=1, le=1000)] = PlannerOptions.horizon  # horizon: steps planned ahead
    """horizon: steps planned ahead, H."""
    iterations: Annotated[int, Field(ge=1, le=1000)] = (
        PlannerOptions.iterations
    )  # horizon, mission, clairvoyant: optimizer iterations per step
    """horizon, mission, clairvoyant: optimizer iterations per step (horizon: 4x at the first; mission: 3x)."""
    deadline: Annotated[float, Field(gt=0)] | None = (
        None  # mission: the time [s] whose covariance counts (absent: the end)
    )
    """[s] mission: plan for the covariance at this time (until it has passed; absent: the end)."""
    path_weight: Annotated[float, Field(ge=0, le=1000)] = (
        PlannerOptions.path_weight
    )  # mission: weight of the plan's average log criterion
    """mission: weight of the plan's average log criterion beside the end's."""
    localize_weight: Annotated[float, Field(ge=0, le=1000)] = (
        PlannerOptions.localize_weight
    )  # mission: cost of a step not yet localized
    """mission: cost of each step before sqrt(trace P) < localize_radius (0: off)."""
    localize_radius: Annotated[float, Field(gt=0)] = (
        PlannerOptions.localize_radius
    )  # mission: [m] localized below this sqrt(trace P)
    """[m] mission: localized means an expected error sqrt(trace P) below this."""
    localize_deadline: Annotated[float, Field(gt=0)] | None = (
        None  # mission: [s] localized by then (absent: when gradient would be)
    )
    """[s] mission: localized by then (absent: when gradient would be, predicted)."""
    localize_penalty: Annotated[float, Field(ge=0, le=1e6)] = (
        PlannerOptions.localize_penalty
    )  # mission: the deadline's penalty (0: none)
    """mission: weight of the deadline's penalty (0: no deadline)."""

    @field_validator("grid")
    @classmethod
    def _odd_grid(cls, v: int) -> int:
        if v % 2 == 0:
            raise ValueError(f"must be odd (the straight-ahead heading is on the grid), got {v}")
        return v

    def options(self) -> PlannerOptions:
        return PlannerOptions(
            grid=self.grid,
            sweeps=self.sweeps,
            horizon=self.horizon,
            iterations=self.iterations,
            deadline=self.deadline,
            path_weight=self.path_weight,
            localize_weight=self.localize_weight,
            localize_radius=self.localize_radius,
            localize_deadline=self.localize_deadline,
            localize_penalty=self.localize_penalty,
        )

    @field_validator("method")
    @classmethod
    def _known_method(cls, v: str) -> str:
        get_planner(v)  # raises ValueError naming the choices
        return v

    @field_validator("criterion")
    @classmethod
    def _known_criterion(cls, v: str) -> str:
        get_criterion(v)
        return v


class MissionCfg(StrictModel):
    """`run --qgc-plan`'s mission settings (docs/reference/missions.md); the run ignores them.

    None means the default derived per UAV from its turn radius r = speed / max_turn_rate
    (foxhunt.outputs.waypoint_missions.settings): spacing r, acceptance radius spacing / 4, fence
    margin = the acceptance radius.
    """

    waypoint_spacing: PosDistance | None = None  # m along the planned track between mission waypoints
    """[m] Along the planned track between mission waypoints (absent: each UAV's turn radius)."""
    acceptance_radius: PosDistance | None = None  # m: MAV_CMD_NAV_WAYPOINT param 2
    """[m] MAV_CMD_NAV_WAYPOINT param 2; below waypoint_spacing / 2 (absent: the spacing / 4)."""
    fence_margin: Distance | None = None  # m: the geofence lies this far beyond the planner's area and no-fly circles
    """[m] The geofence lies this far beyond the planner's area and no-fly circles (absent: the acceptance radius)."""
    takeoff: bool = False  # a MAV_CMD_NAV_TAKEOFF item first
    """A MAV_CMD_NAV_TAKEOFF item first."""
    takeoff_altitude: Annotated[float, Field(gt=0, le=MAX_ALTITUDE)] = 50.0  # m above home
    """[m] Above home."""
    return_to_launch: bool = False  # a MAV_CMD_NAV_RETURN_TO_LAUNCH item last
    """A MAV_CMD_NAV_RETURN_TO_LAUNCH item last."""

    @model_validator(mode="after")
    def _radius_below_half_spacing(self) -> MissionCfg:
        spacing, radius = self.waypoint_spacing, self.acceptance_radius
        if spacing is not None and radius is not None and not radius < spacing / 2:
            raise ValueError(
                f"acceptance_radius: must be less than half the waypoint_spacing ({spacing:g} m), got {radius:g}"
            )
        return self


class _EstimatorCommon(StrictModel):
    """The `[estimator]` keys every estimator shares; the tuning keys come from the estimators' own
    parameter classes (`EstimatorCfg` below), which are the one place of their defaults and bounds."""

    method: Choice = DEFAULT_ESTIMATOR  # a name in foxhunt.estimators.ESTIMATORS (the paper's EKF is "ekf")
    """The estimator: gsf the default, ekf the paper's (docs/estimators.md compares them; --estimator overrides it)."""
    process_noise: Annotated[float, Field(ge=0, le=MAX_PROCESS_NOISE)] = 0.0  # m^2/s: Q = process_noise dt I per step
    """[m^2/s] The random walk's diffusion: Q = process_noise dt I per step."""
    # chi-square gate on the normalized innovation squared: a run-step whose NIS exceeds
    # chi2.ppf(gate, N-1) is rejected (no update); absent = no gate
    gate: Annotated[float, Field(gt=0, lt=1)] | None = None
    """Chi-square gate: reject z_k when its NIS > chi2.ppf(gate, N-1); absent: no gate."""
    # after this many consecutive rejections a run's estimator restarts from the prior (0 = never)
    gate_patience: Annotated[int, Field(ge=0)] = 5
    """After this many consecutive rejections the run restarts from the prior (0: never)."""
    # what the filter (and the planners, which plan with the filter's model) are told of the
    # the measurement errors: false = the filter assumes sigma_toa at every range / exact positions
    model_range_noise: bool = True
    """The filter and planners use the range-dependent noise (false: sigma_toa everywhere)."""
    model_position_errors: bool = True
    """... and project the GNSS errors into R (false: the reported positions are exact)."""
    # false: the filter takes the raw range differences (biased by the clock offsets) and ignores [reference]
    model_clock_offsets: bool = True
    """... and calibrate z against [reference] (false: the raw z, biased by the offsets)."""
    # the number of height nodes of the bank (estimators.height) where [prior] altitude_std > 0
    height_nodes: Annotated[int, Field(ge=1, le=201)] = DEFAULT_HEIGHT_NODES
    """The height bank's nodes where [prior] altitude_std > 0."""

    @field_validator("method")
    @classmethod
    def _known_method(cls, v: str) -> str:
        get_estimator(v)  # raises ValueError naming the choices
        return v

    def params(self) -> EstimatorParams:
        """The chosen estimator's parameters (its parameter class, from this table's keys)."""
        cls = get_estimator(self.method).params
        return cls(**{k: getattr(self, k) for k in cls.model_fields})


def _tuning_fields() -> dict[str, Any]:
    """Every registered estimator's parameter fields, as (annotation, FieldInfo) for create_model.

    The table is flat (`[estimator] particles = 500`), so a key means the same for every
    estimator that has it; two estimators declaring one key differently is a programming error.
    """
    fields: dict[str, Any] = {}
    for est in ESTIMATORS.values():
        for name, info in est.params.model_fields.items():
            if name in fields and repr(fields[name][1]) != repr(info):
                raise TypeError(f"estimator parameter {name!r} is declared differently by two estimators")
            fields[name] = (info.annotation, info)
    return fields


if TYPE_CHECKING:  # the type checker sees the common keys; the tuning keys are the estimators' own
    EstimatorCfg = _EstimatorCommon
else:
    EstimatorCfg = create_model("EstimatorCfg", __base__=_EstimatorCommon, **_tuning_fields())


class Scenario(StrictModel):
    name: Name = "unnamed"  # titles the plots
    """Titles the plots; one line."""
    duration: PosFloat  # s
    """[s] A whole multiple of dt."""
    dt: PosFloat  # s
    """[s] The sampling interval T."""
    seed: Annotated[int, Field(ge=0)] = 0
    """Run m uses SeedSequence(seed, spawn_key=(m,))."""
    propagation_speed: Annotated[float, Field(ge=PROPAGATION_SPEED_RANGE[0], le=PROPAGATION_SPEED_RANGE[1])] = (
        SPEED_OF_LIGHT  # m/s
    )
    """[m/s] c."""
    emitter: Emitter
    """The emitter (the truth)."""
    prior: Prior
    """What the filter is told at the start."""
    measurement: Measurement
    """The TOA noise and the measurement errors."""
    uav: list[Uav]  # 2..MAX_UAVS (_uav_count)
    """One table per UAV, in order, 2 to 100; UAV 1 is the TDOA reference."""
    constraints: ConstraintsCfg = ConstraintsCfg()
    """Each key optional; absent: off."""
    planner: PlannerCfg = PlannerCfg()
    """The planner, its criterion and settings."""
    estimator: EstimatorCfg = EstimatorCfg()
    """The estimator and its settings."""
    origin: Origin | None = None  # WGS-84 origin of the local frame
    """Ties the local frame to the Earth: east-north-up at this point (WGS-84)."""
    mission: MissionCfg = MissionCfg()  # run --qgc-plan's mission files
    """The mission files of run --qgc-plan (run without --qgc-plan ignores them)."""
    reference: Reference | None = None  # a reference emitter at a known position (clock calibration)
    """A reference emitter at a known position whose signal every UAV receives: it calibrates the receivers' clock offsets."""

    @model_validator(mode="before")
    @classmethod
    def _resolve_latlon(cls, data: Any) -> Any:
        return _resolve_latlon(data)

    def geodetic_origin(self) -> geodesy.Origin | None:
        """The local frame's origin, or None for a scenario without [origin]."""
        return None if self.origin is None else self.origin.frame()

    @field_validator("uav", mode="before")
    @classmethod
    def _uav_count(cls, v: Any) -> Any:
        if isinstance(v, list) and len(v) < 2:
            raise ValueError(f"need at least 2 [[uav]] tables, got {len(v)}")
        if isinstance(v, list) and len(v) > MAX_UAVS:  # before validating every one of them
            raise ValueError(f"at most {MAX_UAVS} [[uav]] tables, got {len(v)}")
        return v

    @model_validator(mode="after")
    def _whole_steps(self) -> Scenario:
        k = self.duration / self.dt
        if not math.isfinite(k) or k > MAX_STEPS:
            raise ValueError(f"duration: more than {MAX_STEPS} steps of dt")
        if abs(k - round(k)) > 1e-9 * max(1.0, k) or round(k) < 1:
            raise ValueError("duration: must be a whole positive multiple of dt")
        return self

    @model_validator(mode="after")
    def _resolvable(self) -> Scenario:
        noise = self.propagation_speed * self.measurement.sigma_toa  # m, range noise per TOA
        if noise < MIN_RANGE_NOISE:
            raise ValueError(
                f"measurement.sigma_toa: the range noise propagation_speed x sigma_toa is {noise:g} m, "
                f"below {MIN_RANGE_NOISE:g} m"
            )
        widest = math.sqrt(float(np.linalg.eigvalsh(self.prior.matrix())[-1]))
        if widest > MAX_PRIOR_TO_NOISE * noise:
            raise ValueError(
                f"prior: {widest:g} m wide is more than {MAX_PRIOR_TO_NOISE:g} times the range noise "
                f"propagation_speed x sigma_toa = {noise:g} m"
            )
        return self

    @model_validator(mode="after")
    def _clocks_calibrated(self) -> Scenario:
        ms = self.measurement
        if ms.clock_offsets and self.estimator.model_clock_offsets and self.reference is None:
            key = "clock_offset_std" if ms.clock_offset_std > 0.0 else "clock_drift_std"
            raise ValueError(
                f"measurement.{key}: the receivers' clock offsets cannot be estimated without a reference "
                "emitter (the filters have a 2-D state, no clock states); add a [reference] table "
                "(position = [x, y]) or set [estimator] model_clock_offsets = false (a biased filter)"
            )
        placed = any(u.position_std > 0.0 or u.position_bias_std > 0.0 for u in self.uav)
        if self.reference is not None and placed:
            raise ValueError(
                "reference: not supported together with [[uav]] position errors (they move the "
                "reference's range differences too, correlated with the emitter's: not modelled)"
            )
        if (
            any(u.position_bias_std > 0.0 for u in self.uav)
            and self.estimator.model_position_errors
            and self.estimator.method not in BIAS_ESTIMATORS
        ):
            raise ValueError(
                f"estimator.method: {self.estimator.method!r} does not estimate a GNSS bias ([[uav]] "
                f"position_bias_std; the filters that do: {', '.join(BIAS_ESTIMATORS)}); choose one of them or set "
                "[estimator] model_position_errors = false"
            )
        if ms.clock_offsets and any(u.position_bias_std > 0.0 for u in self.uav):
            raise ValueError(
                "measurement.clock_offset_std: not supported together with [[uav]] position_bias_std "
                "(the bound has no joint recursion over both)"
            )
        return self

    @model_validator(mode="after")
    def _motion_supported(self) -> Scenario:
        if self.emitter.motion == "static":
            for key, unset in (
                ("velocity", self.prior.velocity is None),
                ("velocity_std", self.prior.velocity_std == 0.0),
            ):
                if not unset:
                    raise ValueError(
                        f'prior.{key}: a velocity prior for a static emitter; set [emitter] motion = "constant_velocity"'
                    )
            return self
        refused = (
            ("prior.altitude_std", self.prior.altitude_std > 0.0, "an unknown emitter height"),
            ("uav.position_std", any(u.position_std > 0.0 for u in self.uav), "the UAVs' GNSS errors"),
            ("uav.position_bias_std", any(u.position_bias_std > 0.0 for u in self.uav), "the UAVs' GNSS biases"),
            ("measurement.clock_offset_std", self.measurement.clock_offsets, "receiver clock offsets"),
            ("reference", self.reference is not None, "a reference emitter"),
            (
                "measurement.path_loss_exponent",
                self.measurement.path_loss_exponent is not None,
                "a range-dependent noise",
            ),
        )
        if self.prior.velocity_std == 0.0 and self.estimator.method in ("iekf", "ukf", "pf"):
            raise ValueError(
                f"prior.velocity_std: {self.estimator.method!r} needs a velocity std > 0 (it inverts or draws "
                "from the prior's covariance); 0, a known velocity, is for gsf and ekf"
            )
        for key, given, what in refused:
            if given:
                raise ValueError(
                    f'{key}: {what} is not supported with [emitter] motion = "constant_velocity" (the posterior '
                    "bound has no joint recursion over both)"
                )
        return self

    @model_validator(mode="after")
    def _height_supported(self) -> Scenario:
        if self.prior.altitude_std == 0.0:
            return self
        if self.reference is not None:
            raise ValueError(
                "prior.altitude_std: an unknown emitter height is not supported together with [reference] "
                "(the reference's calibration would need the height too)"
            )
        if any(u.position_std > 0.0 or u.position_bias_std > 0.0 for u in self.uav):
            raise ValueError(
                "prior.altitude_std: an unknown emitter height is not supported together with [[uav]] "
                "position errors (the bound has no joint recursion over both)"
            )
        if self.measurement.clock_offsets:
            raise ValueError(
                "prior.altitude_std: an unknown emitter height is not supported together with receiver "
                "clock offsets (the bound has no joint recursion over both)"
            )
        return self

    @property
    def steps(self) -> int:
        """K, the number of measurement steps."""
        return round(self.duration / self.dt)

    def with_overrides(self, **sections: Any) -> Scenario:
        """A copy with some keys replaced, validated again; e.g. planner={"method": "orbit"}.

        Points given as `latlon` are resolved again (see one_source_per_point): a new
        origin or altitude moves them; a local position set by the override wins.
        """
        data = self.model_dump()
        touched: set[tuple[int, Any]] = set()
        for key, value in sections.items():
            base = data.get(key)
            data[key] = {**base, **value} if isinstance(value, dict) and isinstance(base, dict) else value
            tables = data[key] if isinstance(data[key], list) else [data[key]]  # [[uav]] given whole
            given = [value] if isinstance(value, dict) else value if isinstance(value, list) else []
            for table, keys in zip(tables, given):
                if isinstance(table, dict) and isinstance(keys, dict):
                    touched.update((id(table), k) for k in keys)
        one_source_per_point(data, touched)
        return validate_scenario(data, self.name)

    def to_dict(self) -> dict[str, Any]:
        """The resolved scenario, with defaults filled in (JSON-ready); the measurement-error keys only where they
        are not at their defaults (OMITTED_AT_DEFAULT), so that every output of a scenario without
        them (summary.json, a sweep cell's key, runs.parquet's metadata) keeps its bytes."""
        data = self.model_dump(mode="json")
        for table, default in OMITTED_TABLES_AT_DEFAULT.items():
            if data.get(table, default) == default:
                data.pop(table, None)
        for table, defaults in OMITTED_AT_DEFAULT.items():
            for t in data[table] if isinstance(data[table], list) else [data[table]]:
                for key, default in defaults.items():
                    if t.get(key, default) == default:
                        t.pop(key, None)
        return data


# Keys added after the first outputs were pinned (the measurement errors, mission's localization deadline)
# that Scenario.to_dict leaves out at these, their default values.
OMITTED_AT_DEFAULT: dict[str, dict[str, Any]] = {
    "emitter": {"motion": "static", "velocity": None, "acceleration_std": 0.0},
    "measurement": {
        "reference_range": None,
        "path_loss_exponent": None,
        "clock_offset_std": 0.0,
        "clock_drift_std": 0.0,
    },
    "uav": {"position_std": 0.0, "position_bias_std": 0.0, "position_bias_tau": None},
    "estimator": {
        "model_range_noise": True,
        "model_position_errors": True,
        "model_clock_offsets": True,
        "height_nodes": DEFAULT_HEIGHT_NODES,
    },
    "prior": {"altitude": None, "altitude_std": 0.0, "velocity": None, "velocity_std": 0.0},
    "planner": {"localize_deadline": None, "localize_penalty": PlannerOptions.localize_penalty},
}
# Tables (the measurement errors) that Scenario.to_dict leaves out at these, their default values.
OMITTED_TABLES_AT_DEFAULT: dict[str, Any] = {"reference": None}

BUILTIN = ("default", "tight", "three_uav")


def one_source_per_point(data: dict[str, Any], touched: set[tuple[int, Any]]) -> None:
    """Make a resolved scenario's points resolvable again after overrides, in place.

    A resolved scenario holds a point given as `latlon` twice: as `latlon` and as the local
    `position` (`mean` for the prior) it resolved to. After an override the two may disagree
    (a new origin or altitude, or one of them set): the local one wins where it was just set
    (`(id(table), key)` in touched), else `latlon`; the other is dropped, so that validation
    resolves the point again.
    """
    uavs: list = data["uav"] if isinstance(data.get("uav"), list) else []
    for table, local in (
        (data.get("emitter"), "position"),
        (data.get("prior"), "mean"),
        *((u, "position") for u in uavs),
    ):
        if not isinstance(table, dict) or table.get("latlon") is None:
            continue
        if (id(table), local) in touched:
            table["latlon"] = None
        else:
            table.pop(local, None)


def _resolve_latlon(data: Any) -> Any:
    """Fill `position` (`mean` for the prior) from `latlon` via [origin], before validation.

    Exactly one of the two keys is given; both are accepted only when they agree
    to 1e-6 m (a resolved scenario, e.g. summary.json's, read back). The point
    converted is at the object's local altitude (the emitter's for the prior).
    """
    if not isinstance(data, dict):
        return data
    data = dict(data)
    origin = None
    if isinstance(data.get("origin"), dict):
        try:
            origin = Origin.model_validate(data["origin"]).frame()
        except ValidationError as exc:
            raise ValueError(_format_loc(("origin",)) + "." + format_error(exc.errors()[0])) from None
    emitter = data.get("emitter")
    z_e = emitter.get("altitude", 0.0) if isinstance(emitter, dict) else 0.0
    tables: list[tuple[str, str, Any]] = [("emitter", "position", emitter), ("prior", "mean", data.get("prior"))]
    if isinstance(data.get("uav"), list):
        tables += [(f"uav[{i + 1}]", "position", u) for i, u in enumerate(data["uav"])]
    resolved: dict[str, dict] = {}
    for where, key, table in tables:
        if not isinstance(table, dict) or table.get("latlon") is None:
            continue
        latlon = table["latlon"]
        if origin is None:
            raise ValueError(f"{where}.latlon: needs an [origin] table (latitude, longitude, altitude)")
        ok = (
            isinstance(latlon, list)
            and len(latlon) == 2
            and all(isinstance(a, (int, float)) and not isinstance(a, bool) and math.isfinite(a) for a in latlon)
        )
        if not ok:
            raise ValueError(
                f"{where}.latlon: must be two numbers [latitude, longitude] in degrees, got {echo(latlon)}"
            )
        try:
            _check_latlon(latlon)
        except ValueError as exc:
            raise ValueError(f"{where}.latlon: {exc}") from None
        up = table.get("altitude", 0.0) if key == "position" else z_e
        up = up if isinstance(up, (int, float)) and math.isfinite(up) else 0.0
        xy = geodesy.latlon_to_xy(latlon, float(up), origin)
        if key in table:
            given = table[key]
            same = isinstance(given, list) and len(given) == 2 and all(isinstance(a, (int, float)) for a in given)
            if not (same and math.dist(given, xy) <= 1e-6):
                raise ValueError(f"{where}: give exactly one of '{key}' and 'latlon'")
        resolved[where] = {**table, key: xy}
    if not resolved:
        return data
    for name in ("emitter", "prior"):
        if name in resolved:
            data[name] = resolved[name]
    if "uav" in data and isinstance(data["uav"], list):
        data["uav"] = [resolved.get(f"uav[{i + 1}]", u) for i, u in enumerate(data["uav"])]
    return data


def _format_loc(loc: tuple) -> str:
    """('uav', 1, 'speed') -> 'uav[2].speed' (1-based, like "UAV 1"); odd keys quoted."""
    out = ""
    for part in loc:
        if isinstance(part, int):
            out += f"[{part + 1}]"
        else:
            out += ("." if out else "") + quote_key(part)
    return out


_BOUND_WORDS = {
    "greater_than": "greater than",
    "greater_than_equal": "greater than or equal to",
    "less_than": "less than",
    "less_than_equal": "less than or equal to",
}
_BOUND_KEYS = {"greater_than": "gt", "greater_than_equal": "ge", "less_than": "lt", "less_than_equal": "le"}


def format_error(err: Mapping[str, Any]) -> str:
    """One pydantic error as one line, `key.path: message (got value)`, as scenario and sweep errors print it."""
    loc = _format_loc(err["loc"])
    msg, kind, ctx = err["msg"], err["type"], err.get("ctx") or {}
    show_input = True
    if kind == "value_error":
        msg = msg.removeprefix("Value error, ")
        show_input = False
        # Cross-field checks name their key first: "covariance: must be ..."
        head, sep, rest = msg.partition(": ")
        if sep and " " not in head:
            loc = f"{loc}.{head}" if loc else head
            msg = rest
    elif kind == "string_too_long":
        msg, show_input = f"must be at most {ctx['max_length']} characters, got {len(err['input'])}", False
    elif kind in ("too_short", "too_long"):
        n = ctx["min_length"] if kind == "too_short" else ctx["max_length"]
        bound = f"at least {n}" if kind == "too_short" else f"at most {n}"
        msg, show_input = f"must have {bound} item{'' if n == 1 else 's'}, got {ctx['actual_length']}", False
    elif kind in _BOUND_WORDS and isinstance(ctx.get(_BOUND_KEYS[kind]), (int, float)):
        msg = f"Input should be {_BOUND_WORDS[kind]} {ctx[_BOUND_KEYS[kind]]:g}"  # 1e-12, not 0.000000000001
    elif kind == "extra_forbidden":
        msg, show_input = "unknown key", False
    elif kind == "missing":
        msg, show_input = "missing required key", False
    got = err.get("input")
    if show_input and not isinstance(got, (dict, list)):
        msg += f" (got {echo(got)})"
    return f"{loc}: {msg}" if loc else msg


def validate_scenario(data: dict[str, Any], origin: str = "scenario") -> Scenario:
    """Validate a parsed TOML document; raises ScenarioError naming the first bad key."""
    try:
        return Scenario.model_validate(data)
    except ValidationError as exc:
        raise ScenarioError(f"{origin}: {format_error(exc.errors()[0])}") from None


def parse_scenario(text: str, origin: str = "scenario") -> Scenario:
    """Parse and validate TOML text; `origin` names it in errors."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(f"{origin}: TOML syntax error: {exc}") from None
    return validate_scenario(data, origin)


def load_scenario(source: str | Path) -> Scenario:
    """A scenario from a TOML file path, or a built-in one by name (e.g. "default")."""
    path = Path(source)
    if path.is_file():
        return parse_scenario(read_bounded(path, "scenario", ScenarioError), str(path))
    if str(source) in BUILTIN:
        text = resources.files("foxhunt").joinpath(f"scenarios/{source}.toml").read_text(encoding="utf-8")
        return parse_scenario(text, f"built-in scenario {source!r}")
    if path.exists():
        raise ScenarioError(f"{path}: not a file")
    raise ScenarioError(
        f"{source}: no such scenario file, and no built-in scenario of that name (built-in: {', '.join(BUILTIN)})"
    )
