"""The records of an output folder as the map page draws them (`foxhunt view`, `fly --map`).

`read_folder(DIR)` recognizes the folder by the files a command wrote into it and turns them into
one JSON-ready dict in the local east/north frame [m] (the scenario's, or locate's origin):

- `fly`: decisions.jsonl (one record per step), log.csv (the emissions' TOAs and fixes) and
  scenario.json (the resolved scenario fly wrote at its start; `scenario=` for a flight recorded
  before fly wrote one);
- `run`: trajectory.csv and summary.json;
- `montecarlo` (and `demo`): summary.json with `configs`: run 0 of one configuration, simulated
  again from the resolved scenario (no file keeps it; run m is the same numbers alone as in the
  batch, SPEC section 5), `config=` choosing which (default: the first);
- `locate`: locate.json and the log it names (read, never served), one step per emission.

The dict (docs/map.md lists every key): `kind`, `title`, `origin` ({latitude, longitude,
altitude} or null), `n_uav`, `emitter_altitude` [m up], `uav_altitude` (N,) [m up], `area`
([[x0, y0], [x1, y1]] or null), `no_fly` ([{center: [x, y], radius}] [m]), `standoff` [m or null],
`configs` / `config` (montecarlo), `final` ({est, cov} or null: locate's estimate), `steps`: per
step {k, t [s], uavs: (N, 2) [m] or null per UAV, est: [x, y] or null, est_latlon: [lat, lon]
[deg] or null (with an origin), cov: 2x2 [m^2] or null,
truth: [x, y] or null, tdoa: null or {ref: [x, y, up] of the reference UAV, others: [{uav, pos:
[x, y, up], z}]} with z = r_ref - r_uav [m] (range differences, SPEC section 6), targets: per
UAV [x, y] or null (fly's targets sent), flags, events}. A fly folder's also has `skipped_lines`
(lines of decisions.jsonl that are no step's record). `FlightRecords` reads a flight as it grows
(the server keeps one). Nothing here serves or draws.
"""

from __future__ import annotations

import csv
import json
import math
from collections.abc import Mapping, Sequence
from decimal import Decimal, InvalidOperation
from pathlib import Path
from typing import Any

from foxhunt import geodesy, geoid
from foxhunt.scenario import Scenario, ScenarioError, load_scenario, validate_scenario

KINDS = ("fly", "run", "montecarlo", "locate")
FLY_SCENARIO = "scenario.json"  # what fly writes beside decisions.jsonl for the map
DEFAULT_SPEED = 299792458.0  # m/s, the scenario's default propagation speed


class RecordsError(ValueError):
    """A folder the map cannot show (one line naming the folder and the problem)."""


def kind_of(folder: Path) -> str:
    """Which command wrote `folder`: 'fly', 'run', 'montecarlo' or 'locate'; RecordsError if none did."""
    if not folder.is_dir():
        raise RecordsError(f"{folder}: no such folder")
    if (folder / "decisions.jsonl").is_file():
        return "fly"
    if (folder / "trajectory.csv").is_file() and (folder / "summary.json").is_file():
        return "run"
    if (folder / "summary.json").is_file():
        summary = _json(folder / "summary.json")
        if isinstance(summary, dict) and isinstance(summary.get("configs"), list) and summary["configs"]:
            return "montecarlo"
    if (folder / "locate.json").is_file():
        return "locate"
    raise RecordsError(
        f"{folder}: not a folder that run, montecarlo, locate or fly wrote (no trajectory.csv with "
        "summary.json, no study summary.json, no locate.json, no decisions.jsonl)"
    )


def read_folder(folder: str | Path, config: str | None = None, scenario: str | None = None) -> dict[str, Any]:
    """The records of `folder` (module doc). config: the montecarlo configuration's label;
    scenario: the scenario of a fly folder without scenario.json (a path or built-in name)."""
    folder = Path(folder)
    kind = kind_of(folder)
    if kind == "fly":
        return FlightRecords(folder, scenario).read()
    if kind == "run":
        return _run(folder)
    if kind == "montecarlo":
        return _montecarlo(folder, config)
    return _locate(folder)


# -- helpers ---------------------------------------------------------------------------------
def _json(path: Path) -> Any:
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise RecordsError(f"{path}: not readable JSON ({exc})") from None


def _scenario(data: Any, where: Path) -> Scenario:
    if not isinstance(data, dict):
        raise RecordsError(f"{where}: no resolved scenario in it")
    try:
        return validate_scenario(data, str(where))
    except ScenarioError as exc:
        raise RecordsError(str(exc)) from None


def _origin(sc: Scenario) -> dict | None:
    o = sc.geodetic_origin()
    return None if o is None else {"latitude": o.latitude, "longitude": o.longitude, "altitude": o.altitude}


def _frame(sc: Scenario, kind: str, title: str) -> dict[str, Any]:
    """The keys that come from the scenario: origin, altitudes, constraints."""
    c = sc.constraints
    return {
        "kind": kind,
        "title": title,
        "origin": _origin(sc),
        "n_uav": len(sc.uav),
        "emitter_altitude": float(sc.emitter.altitude),
        "uav_altitude": [float(u.altitude) for u in sc.uav],
        "area": None if c.area is None else [list(map(float, p)) for p in c.area],
        "no_fly": [{"center": list(map(float, z.center)), "radius": float(z.radius)} for z in c.no_fly],
        "standoff": float(c.standoff) if c.standoff else None,
        "speed": float(sc.propagation_speed),
        "final": None,
    }


def _num(v: Any) -> float | None:
    """A cell as a finite float, or None (empty, NaN)."""
    if v is None or v == "":
        return None
    try:
        x = float(v)
    except (TypeError, ValueError):
        return None
    return x if math.isfinite(x) else None


def _steps_from_columns(rows: Sequence[Mapping[str, Any]], n: int, altitudes: Sequence[float]) -> list[dict]:
    """trajectory.csv's rows (dicts of cells: text or numbers) -> the steps."""
    steps = []
    for row in rows:
        uavs = [[_num(row.get(f"uav{i}_x")), _num(row.get(f"uav{i}_y"))] for i in range(1, n + 1)]
        ups = [_num(row.get(f"uav{i}_z")) for i in range(1, n + 1)]
        zs = [_num(row.get(f"z{j}")) for j in range(2, n + 1)]
        flags = str(row.get("flags") or "").split()
        tdoa = None
        if all(c is not None for c in uavs[0]) and any(z is not None for z in zs) and "impossible" not in flags:
            ref = [*uavs[0], ups[0] if ups[0] is not None else altitudes[0]]
            others = [
                {
                    "uav": j + 2,
                    "pos": [*uavs[j + 1], ups[j + 1] if ups[j + 1] is not None else altitudes[j + 1]],
                    "z": z,
                }
                for j, z in enumerate(zs)
                if z is not None
            ]
            tdoa = {"ref_uav": 1, "ref": ref, "others": others}
        est = [_num(row.get("est_x")), _num(row.get("est_y"))]
        est_ll = [_num(row.get("est_lat")), _num(row.get("est_lon"))]  # with an [origin]
        cov = [_num(row.get(k)) for k in ("cov_xx", "cov_xy", "cov_yy")]
        truth = [_num(row.get("true_x")), _num(row.get("true_y"))]
        steps.append(
            {
                "k": int(float(row["k"])),
                "t": _num(row.get("t")),
                "uavs": [u if None not in u else None for u in uavs],
                "est": est if None not in est else None,
                "est_latlon": est_ll if None not in est_ll else None,
                "cov": None if None in cov else [[cov[0], cov[1]], [cov[1], cov[2]]],
                "truth": truth if None not in truth else None,
                "tdoa": tdoa,
                "targets": None,
                "flags": flags,
                "events": [],
            }
        )
    return steps


# -- run, montecarlo -------------------------------------------------------------------------
def _run(folder: Path) -> dict[str, Any]:
    summary = _json(folder / "summary.json")
    sc = _scenario(summary.get("scenario") if isinstance(summary, dict) else None, folder / "summary.json")
    try:
        with open(folder / "trajectory.csv", newline="", encoding="utf-8") as f:
            rows = list(csv.DictReader(f))
    except (OSError, UnicodeDecodeError, csv.Error) as exc:
        raise RecordsError(f"{folder / 'trajectory.csv'}: not readable ({exc})") from None
    if not rows or "k" not in rows[0]:
        raise RecordsError(f"{folder / 'trajectory.csv'}: no rows with a k column")
    title = f"{sc.name}: {summary.get('planner')}-{summary.get('criterion')}, run {summary.get('run_index', 0)}"
    out = _frame(sc, "run", title)
    try:
        out["steps"] = _steps_from_columns(rows, len(sc.uav), out["uav_altitude"])
    except (KeyError, ValueError) as exc:
        raise RecordsError(f"{folder / 'trajectory.csv'}: a bad row ({exc})") from None
    return out


def _montecarlo(folder: Path, config: str | None) -> dict[str, Any]:
    from foxhunt.outputs import files  # the trajectory columns, as run writes them
    from foxhunt.scenario_to_problem import problem_from_scenario
    from foxhunt.sim import studies

    summary = _json(folder / "summary.json")
    sc = _scenario(summary.get("scenario"), folder / "summary.json")
    configs = [c for c in summary["configs"] if isinstance(c, dict) and "label" in c]
    labels = [str(c["label"]) for c in configs]
    chosen = configs[labels.index(config)] if config in labels else configs[0] if configs else None
    if chosen is None:
        raise RecordsError(f"{folder / 'summary.json'}: configs without labels")
    over: dict[str, Any] = {"planner": {"method": chosen.get("planner"), "criterion": chosen.get("criterion")}}
    if chosen.get("estimator"):
        over["estimator"] = {"method": chosen["estimator"]}
    try:
        run_sc = sc.with_overrides(**over)
    except ScenarioError as exc:
        raise RecordsError(f"{folder / 'summary.json'}: configuration {chosen['label']}: {exc}") from None
    problem = problem_from_scenario(run_sc)
    report = studies.run_once(run_sc, problem, 0)  # what `foxhunt run --run-index 0` writes
    cols = files.trajectory_arrays(report.trajectories, problem.times, problem.world.fleet.altitude)
    if report.uav_latlon is not None and report.est_latlon is not None:
        cols |= files.trajectory_geodetic_arrays(report.uav_latlon[None], report.est_latlon[None])
    rows = [dict(zip(cols, values)) for values in zip(*(c.tolist() for c in cols.values()))]
    out = _frame(sc, "montecarlo", f"{sc.name}: {chosen['label']}, run 0 (simulated again from summary.json)")
    out["configs"], out["config"] = labels, str(chosen["label"])
    out["steps"] = _steps_from_columns(rows, len(sc.uav), out["uav_altitude"])
    return out


# -- the flight logs: fly and locate ---------------------------------------------------------
def _log_emissions(path: Path) -> dict[str, list[tuple[int, float, float, float, Decimal]]]:
    """log.csv (locate's format) -> {time text: [(uav, lat, lon, alt, toa)]} (see _add_rows)."""
    out: dict[str, list[tuple[int, float, float, float, Decimal]]] = {}
    try:
        with open(path, newline="", encoding="utf-8") as f:
            _add_rows(out, csv.DictReader(f))
    except (OSError, UnicodeDecodeError, csv.Error):
        return {}
    return out


def _add_rows(out: dict[str, list[tuple[int, float, float, float, Decimal]]], rows) -> None:
    """Rows of a flight log (dicts of cells) into out, by emission time: the TOAs exact decimals
    (absolute GPS seconds keep their nanoseconds in differences); bad rows skipped (the map shows
    what it can; `locate` names them)."""
    try:
        for row in rows:
            try:
                key = str(Decimal(row["time"]).normalize())
                item = (int(row["uav"]), float(row["lat"]), float(row["lon"]), float(row["alt"]))
                toa = Decimal(row["toa"])
            except (KeyError, TypeError, ValueError, InvalidOperation):
                continue
            if all(map(math.isfinite, item[1:])) and toa.is_finite():
                out.setdefault(key, []).append((*item, toa))
    except csv.Error:
        return


def _tdoa(rows: list[tuple[int, float, float, float, Decimal]], origin: geodesy.Origin, speed: float) -> dict | None:
    """An emission's rows -> the step's tdoa (the lowest UAV id heard is the reference)."""
    rows = sorted(rows)
    if len(rows) < 2:
        return None
    x, y, up = geodesy.to_local([r[1] for r in rows], [r[2] for r in rows], [r[3] for r in rows], origin)
    pos = [[float(x[i]), float(y[i]), float(up[i])] for i in range(len(rows))]
    ref_toa, c = rows[0][4], Decimal(repr(speed))
    # z_j = r_ref - r_j = c (toa_ref - toa_j): the emission time cancels, the decimals keep the ns
    others = [{"uav": r[0], "pos": pos[i], "z": float((ref_toa - r[4]) * c)} for i, r in enumerate(rows) if i > 0]
    return {"ref_uav": rows[0][0], "ref": pos[0], "others": others}


def fly_scenario(folder: Path, scenario: str | None) -> Scenario:
    """The scenario of a fly folder: its scenario.json, else `scenario` (path or built-in name)."""
    path = folder / FLY_SCENARIO
    if path.is_file():
        data = _json(path)
        return _scenario(data.get("scenario") if isinstance(data, dict) else None, path)
    if scenario is None:
        raise RecordsError(
            f"{folder}: a flight without {FLY_SCENARIO} (recorded by an older fly): give its scenario with --scenario"
        )
    try:
        return load_scenario(scenario)
    except ScenarioError as exc:
        raise RecordsError(str(exc)) from None


def _fix_xy(uav: Mapping[str, Any], origin: geodesy.Origin) -> list[float] | None:
    """A decisions record's UAV fix (lat, lon, alt above mean sea level) -> [x, y] [m], as fly
    converts its fixes (the height through the geoid to the ellipsoid)."""
    fix = uav.get("fix")
    if not isinstance(fix, dict) or fix.get("lat") is None or fix.get("lon") is None:
        return None
    lat, lon = float(fix["lat"]), float(fix["lon"])
    msl = fix.get("alt_msl")
    alt = origin.altitude if msl is None else float(geoid.msl_to_ellipsoidal(float(msl), lat, lon))
    x, y, _ = geodesy.to_local(lat, lon, alt, origin)
    return [float(x), float(y)]


class FlightRecords:
    """A fly folder's records, read as the flight appends to them: each read() parses only the
    lines of decisions.jsonl and log.csv added since the last one (a flight of hours stays cheap
    to follow), and a step, once built, is kept (its emission's rows are in log.csv before its
    decisions line is written). A file that shrank (another flight in the folder) starts over."""

    def __init__(self, folder: Path, scenario: str | None = None):
        self.folder, self.scenario = folder, scenario
        self._frame: dict[str, Any] | None = None
        self._origin: geodesy.Origin | None = None
        self._restart()

    def _restart(self) -> None:
        self._decisions_at = self._log_at = 0  # bytes parsed so far
        self._log_header: list[str] | None = None
        self._emissions: dict[str, list[tuple[int, float, float, float, Decimal]]] = {}
        self._steps: list[dict[str, Any]] = []
        self._skipped = 0  # decisions lines that are not a step's record

    def read(self) -> dict[str, Any]:
        if self._frame is None:
            sc = fly_scenario(self.folder, self.scenario)
            origin = sc.geodetic_origin()
            if origin is None:
                raise RecordsError(f"{self.folder}: the flight's scenario has no [origin]")
            self._frame, self._origin = _frame(sc, "fly", f"{sc.name}: flight {self.folder.name}"), origin
        try:
            if (self.folder / "decisions.jsonl").stat().st_size < self._decisions_at:
                self._restart()
        except OSError as exc:
            raise RecordsError(f"{self.folder / 'decisions.jsonl'}: not readable ({exc})") from None
        self._read_log()
        data, self._decisions_at = _new_lines(self.folder / "decisions.jsonl", self._decisions_at)
        for line in data.splitlines():
            try:
                rec = json.loads(line)
                self._steps.append(self._step(rec))
            except (json.JSONDecodeError, UnicodeDecodeError, TypeError, ValueError, KeyError, AttributeError):
                self._skipped += 1  # not a record fly writes: the map shows the others
        return {**self._frame, "steps": list(self._steps), "skipped_lines": self._skipped}

    def _read_log(self) -> None:
        path = self.folder / "log.csv"
        try:
            if path.stat().st_size < self._log_at:
                self._log_at, self._log_header, self._emissions = 0, None, {}
        except OSError:
            return  # not yet: a step without its emission's rows draws no hyperbola
        data, self._log_at = _new_lines(path, self._log_at)
        lines = data.decode("utf-8", errors="replace").splitlines()
        if self._log_header is None and lines:
            self._log_header = next(csv.reader([lines.pop(0)]))
        if self._log_header is not None:
            _add_rows(self._emissions, csv.DictReader(lines, fieldnames=self._log_header))

    def _step(self, rec: dict) -> dict[str, Any]:
        """One decisions.jsonl record -> the step (module doc)."""
        frame, origin = self._frame, self._origin
        assert frame is not None and origin is not None  # read() made them first
        n = frame["n_uav"]
        uavs: list[list[float] | None] = [None] * n
        targets: list[list[float] | None] = [None] * n
        for u in rec.get("uavs") or []:
            i = int(u.get("id", 0)) - 1
            if 0 <= i < n:
                uavs[i] = _fix_xy(u, origin)
        for s in rec.get("sent") or []:
            i = int(s.get("id", 0)) - 1
            if 0 <= i < n and s.get("x") is not None and s.get("y") is not None:
                targets[i] = [float(s["x"]), float(s["y"])]
        est, cov = rec.get("estimate"), rec.get("covariance")
        emission = rec.get("emission") or {}
        tdoa = None
        if isinstance(emission, dict) and emission.get("gps_time") is not None:
            try:
                key = str(Decimal(str(emission["gps_time"])).normalize())
            except InvalidOperation:
                key = ""
            if key in self._emissions:
                tdoa = _tdoa(self._emissions[key], origin, frame["speed"])
        events = [str(e) for e in rec.get("events") or []]
        if rec.get("error"):
            events.append(str(rec["error"]))
        return {
            "k": int(rec.get("k", len(self._steps))),
            "t": _num(rec.get("t")),
            "uavs": uavs,
            "est": [float(est["x"]), float(est["y"])] if isinstance(est, dict) else None,
            "est_latlon": [float(est["lat"]), float(est["lon"])] if isinstance(est, dict) and "lat" in est else None,
            "cov": [[float(v) for v in row] for row in cov] if isinstance(cov, list) else None,
            "truth": None,
            "tdoa": tdoa,
            "targets": targets,
            "flags": [str(f) for f in rec.get("flags") or []],
            "events": events,
        }


def _new_lines(path: Path, at: int) -> tuple[bytes, int]:
    """The whole lines of path from byte `at` on (a line being written waits for the next read),
    and the byte after them."""
    try:
        with open(path, "rb") as f:
            f.seek(at)
            data = f.read()
    except FileNotFoundError:
        return b"", at
    except OSError as exc:
        raise RecordsError(f"{path}: not readable ({exc})") from None
    whole = data[: data.rfind(b"\n") + 1]
    return whole, at + len(whole)


def _locate(folder: Path) -> dict[str, Any]:
    info = _json(folder / "locate.json")
    if not isinstance(info, dict) or not isinstance(info.get("origin"), dict):
        raise RecordsError(f"{folder / 'locate.json'}: no origin in it")
    o = info["origin"]
    try:
        origin = geodesy.Origin(float(o["latitude"]), float(o["longitude"]), float(o.get("altitude", 0.0)))
        est = info["estimate"]
        mean = [float(est["x"]), float(est["y"])]
        est_ll = [float(est["lat"]), float(est["lon"])]
        cov = [[float(v) for v in row] for row in info["covariance"]]
    except (KeyError, TypeError, ValueError) as exc:
        raise RecordsError(f"{folder / 'locate.json'}: no estimate and covariance ({exc})") from None
    log = Path(str(info.get("log", "")))
    if not log.is_absolute() and not log.is_file():  # written relative to where locate ran: try beside DIR
        log = folder.parent / log
    emissions = _log_emissions(log) if log.is_file() else {}
    uav_ids = sorted({r[0] for rows in emissions.values() for r in rows}) or [1, 2]
    n = max(uav_ids)
    out: dict[str, Any] = {
        "kind": "locate",
        "title": f"locate {log.name}: {info.get('emissions', '?')} emissions",
        "origin": {"latitude": origin.latitude, "longitude": origin.longitude, "altitude": origin.altitude},
        "n_uav": n,
        # locate.json keeps no emitter height: the hyperbolas are drawn at the origin's (0 up), off
        # by metres only where the emitter is far above or below it and near the UAVs
        "emitter_altitude": 0.0,
        "uav_altitude": [0.0] * n,  # the fixes carry their own heights
        "area": None,
        "no_fly": [],
        "standoff": None,
        "speed": DEFAULT_SPEED,
        "final": {"est": mean, "cov": cov, "est_latlon": est_ll},
    }
    steps: list[dict[str, Any]] = []
    for key in sorted(emissions, key=Decimal):
        rows = emissions[key]
        uavs: list[list[float] | None] = [None] * n
        x, y, _ = geodesy.to_local([r[1] for r in rows], [r[2] for r in rows], [r[3] for r in rows], origin)
        for i, r in enumerate(rows):
            uavs[r[0] - 1] = [float(x[i]), float(y[i])]
        steps.append(
            {
                "k": len(steps),
                "t": float(Decimal(key)),
                "uavs": uavs,
                "est": None,
                "est_latlon": None,
                "cov": None,
                "truth": None,
                "tdoa": _tdoa(rows, origin, DEFAULT_SPEED),
                "targets": None,
                "flags": [],
                "events": [],
            }
        )
    if not steps:  # the log is gone: the estimate alone
        steps.append(
            {"k": 0, "t": 0.0, "uavs": [None] * n, "est": None, "cov": None, "truth": None, "tdoa": None}
            | {"targets": None, "flags": [], "events": [f"log {log} not found: the estimate only"]}
        )
    out["steps"] = steps
    return out
