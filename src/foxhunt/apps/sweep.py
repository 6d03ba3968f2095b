"""Sweeps: a grid over scenario keys, each cell a Monte Carlo, run as Dask tasks.

A sweep file (TOML) names a base scenario, the runs per cell and a grid:

    scenario = "default"          # built-in name, or a path relative to this file
    runs = 1000
    seed = 0                      # optional: overrides the scenario's seed

    [set]                         # optional: fixed overrides for every cell
    duration = 120.0

    [grid]                        # every combination is a cell
    "measurement.sigma_toa" = [1e-8, 2e-8]
    "uav.speed" = [30.0, 40.0]    # every UAV; "uav[2].speed" for the second one
    planner = ["gradient", "straight"]
    criterion = ["D", "A"]

Keys are dotted paths into the scenario (`[grid.measurement]` tables work as
well as quoted dotted keys); `planner` and `criterion` stand for
`planner.method` and `planner.criterion`, and combine like `montecarlo`'s
options (a planner that ignores the criterion runs once).

Every cell's runs 0..runs-1 are split into chunks; each chunk is one Dask task
returning exact metric sums (`metrics.ExactSums`), merged per cell, so the
results have the same bits on any cluster, for any chunk size, as one
process. A finished cell is stored under DIR/cells/KEY/, KEY a hash of its
resolved scenario (seed included), planner, criterion, runs and the foxhunt
version; a rerun skips the cells already there.
"""

from __future__ import annotations

import contextlib
import hashlib
import itertools
import json
import logging
import math
import os
import re
import signal
import threading
import time
import tomllib
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any

import numpy as np
from pydantic import Field, ValidationError

from foxhunt import __version__
from foxhunt.apps.progress import progress as progress_report
from foxhunt.outputs import files
from foxhunt.scenario import (
    Scenario,
    ScenarioError,
    StrictModel,
    cut,
    format_error,
    load_scenario,
    one_source_per_point,
    quote_key,
    read_bounded,
    validate_scenario,
)
from foxhunt.scenario_to_problem import problem_from_scenario
from foxhunt.sim import (
    SimResult,
    configurations,
    label,
    metrics,
    run_chunks,
    simulate,
    study_row,
)
from foxhunt.sim.summary import RMSE_THRESHOLD

DEFAULT_CHUNK = 1000  # runs per task: seconds of work, small against Dask's per-task cost
CONNECT_TIMEOUT = "10s"  # to reach a --scheduler
CELL_FORMAT = 1  # bump when the stored cell layout changes
CONFIG_ALIASES = {"planner": "planner.method", "criterion": "planner.criterion"}
# Sizes beyond which a sweep file is a mistake: every cell is validated when the file is read.
MAX_KEYS = 100  # keys of [set], and of [grid]
MAX_VALUES = 1000  # values of one grid key
MAX_CELLS = 10_000  # combinations of the grid's values (planner and criterion included)
MAX_PATH = 4096  # characters of the scenario path
_SEGMENT = re.compile(r"([A-Za-z_][A-Za-z0-9_]*)(?:\[([1-9][0-9]*)\])?")


class SweepError(ScenarioError):
    """Bad sweep input; one line naming the file and key."""


class SweepFile(StrictModel):
    scenario: Annotated[str, Field(max_length=MAX_PATH)] = "default"
    runs: Annotated[int, Field(ge=1)]
    seed: Annotated[int, Field(ge=0)] | None = None
    set: Annotated[dict[str, Any], Field(default_factory=dict, max_length=MAX_KEYS)]
    grid: Annotated[
        dict[str, Annotated[list[Any], Field(min_length=1, max_length=MAX_VALUES)]],
        Field(min_length=1, max_length=MAX_KEYS),
    ]


@dataclass(frozen=True)
class Cell:
    values: dict[str, Any]  # the varied scenario keys' values (not planner/criterion)
    planner: str
    criterion: str
    scenario: Scenario  # resolved: the base with every override applied
    runs: int

    @property
    def label(self) -> str:
        return label(self.planner, self.criterion)

    @property
    def key(self) -> str:
        """A hash of everything the result depends on."""
        ident = {
            "format": CELL_FORMAT,
            "version": __version__,
            "scenario": self.scenario.to_dict(),
            "planner": self.planner,
            "criterion": self.criterion,
            "runs": self.runs,
        }
        return hashlib.sha256(json.dumps(ident, sort_keys=True).encode()).hexdigest()[:20]


@dataclass(frozen=True)
class Sweep:
    path: Path
    runs: int
    keys: list[str]  # the varied scenario keys, in file order (planner/criterion not among them)
    configs: list[tuple[str, str]]
    cells: list[Cell]


# --------------------------------------------------------------------------- the file


def _flatten(table: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    """{"measurement": {"sigma_toa": [..]}} -> {"measurement.sigma_toa": [..]}; quoted keys stay."""
    out: dict[str, Any] = {}
    for k, v in table.items():
        if isinstance(v, dict):
            out.update(_flatten(v, f"{prefix}{k}."))
        else:
            out[prefix + k] = v
    return out


def _path(key: str) -> list[tuple[str, int | None]]:
    """'uav[2].speed' -> [('uav', 1), ('speed', None)] (indices 1-based in the key, 0-based here)."""
    parts = []
    for seg in CONFIG_ALIASES.get(key, key).split("."):
        m = _SEGMENT.fullmatch(seg)
        if m is None:
            raise ValueError("not a key path such as measurement.sigma_toa or uav[2].speed")
        parts.append((m[1], None if m[2] is None else int(m[2]) - 1))
    return parts


def apply_override(data: dict[str, Any], key: str, value: Any) -> dict[str, Any]:
    """A copy of scenario data (a model_dump) with `key` set to `value`; 'uav.speed' sets every UAV's."""
    data = json.loads(json.dumps(data))  # deep copy of plain data

    def put(node: Any, parts: list[tuple[str, int | None]], where: str) -> None:
        (name, index), rest = parts[0], parts[1:]
        if not isinstance(node, dict):
            raise ValueError(f"{where} is not a table")  # noqa: TRY004 - bad input, as the other errors here
        here = f"{where}.{name}" if where else name
        targets: list[tuple[Any, Any]]  # (container, key or index) pairs to set
        if index is not None:
            items = node.get(name)
            if not isinstance(items, list):
                raise ValueError(f"{here} is not a list of tables")
            if index >= len(items):
                raise ValueError(f"{here}[{index + 1}]: there are only {len(items)}")
            targets, here = [(items, index)], f"{here}[{index + 1}]"
        elif rest and isinstance(node.get(name), list):
            targets = [(node[name], i) for i in range(len(node[name]))]  # e.g. every [[uav]]
        else:
            targets = [(node, name)]
        for container, slot in targets:
            if rest:
                if isinstance(container, dict) and container.get(slot) is None:
                    container[
                        slot
                    ] = {}  # validation then names the unknown key; an absent optional table (None) starts empty
                put(container[slot], rest, here)
            else:
                container[slot] = value
                touched.add((id(container), slot))

    touched: set[tuple[int, Any]] = set()
    put(data, _path(key), "")
    one_source_per_point(data, touched)
    return data


def _validated(data: dict[str, Any], origin: str) -> Scenario:
    try:
        return Scenario.model_validate(data)
    except ValidationError as exc:
        raise SweepError(f"{origin}: {format_error(exc.errors()[0])}") from None


def _override(base: dict[str, Any], key: str, value: Any, origin: str) -> dict[str, Any]:
    try:
        return apply_override(base, key, value)
    except ValueError as exc:
        raise SweepError(f"{origin}: {exc}") from None


def _show(value: Any) -> str:
    """A grid value as an error names it: JSON (a float as Python prints it), cut to ECHO characters."""
    text = repr(value) if isinstance(value, float) else json.dumps(value)
    return cut(text)


def parse_sweep(text: str, path: Path) -> Sweep:
    """Validate a sweep file's text: every key, every grid value on its own, then every cell."""
    name = str(path)
    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise SweepError(f"{name}: TOML syntax error: {exc}") from None
    for table in ("set", "grid"):
        if isinstance(raw.get(table), dict):
            raw[table] = _flatten(raw[table])
    try:
        spec = SweepFile.model_validate(raw)
    except ValidationError as exc:
        raise SweepError(f"{name}: {format_error(exc.errors()[0])}") from None
    combinations = math.prod(len(values) for values in spec.grid.values())  # before validating any cell
    if combinations > MAX_CELLS:
        raise SweepError(
            f"{name}: grid: {combinations} combinations, more than {MAX_CELLS} (each cell is a Monte Carlo study)"
        )

    source = path.parent / spec.scenario
    base_sc = load_scenario(source if source.is_file() else spec.scenario)
    base = base_sc.model_dump()
    if spec.seed is not None:
        base["seed"] = spec.seed
    for key, value in spec.set.items():
        origin = f"{name}: set.{quote_key(key)}"
        base = _override(base, key, value, origin)
        _validated(base, origin)
    base_sc = _validated(base, name)  # the planner and criterion when the grid gives none

    config_keys: dict[str, str] = {}  # canonical path -> the grid key that gives it
    for key in spec.grid:
        canon = CONFIG_ALIASES.get(key, key)
        if canon in CONFIG_ALIASES.values():
            if canon in config_keys:
                raise SweepError(
                    f"{name}: grid.{quote_key(key)}: {canon} is already given as grid.{quote_key(config_keys[canon])}"
                )
            config_keys[canon] = key
    for key, values in spec.grid.items():
        dup = [v for i, v in enumerate(values) if v in values[:i]]
        if dup:
            raise SweepError(f"{name}: grid.{quote_key(key)}: {_show(dup[0])} is listed twice")
        for v in values:  # each value alone first, so an error names its key
            origin = f"{name}: grid.{quote_key(key)} = {_show(v)}"
            _validated(_override(base, key, v, origin), origin)

    keys = [k for k in spec.grid if k not in config_keys.values()]
    planners_ = (
        spec.grid[config_keys["planner.method"]] if "planner.method" in config_keys else [base_sc.planner.method]
    )
    criteria_ = (
        spec.grid[config_keys["planner.criterion"]]
        if "planner.criterion" in config_keys
        else [base_sc.planner.criterion]
    )
    configs = configurations(planners_, criteria_)
    cells = []
    for combo in itertools.product(*(spec.grid[k] for k in keys)):
        data = base
        for k, v in zip(keys, combo):
            data = apply_override(data, k, v)
        for p, c in configs:
            data_pc = {**data, "planner": {**data["planner"], "method": p, "criterion": c}}
            where = ", ".join(f"{k} = {_show(v)}" for k, v in zip(keys, combo)) or "the base scenario"
            sc = _validated(data_pc, f"{name}: grid cell {where}, {label(p, c)}")
            cells.append(Cell(dict(zip(keys, combo)), p, c, sc, spec.runs))
    return Sweep(path, spec.runs, keys, configs, cells)


def load_sweep(path: str | Path) -> Sweep:
    path = Path(path)
    return parse_sweep(read_bounded(path, "sweep", SweepError), path)


# --------------------------------------------------------------------------- running


def run_chunk(scenario_data: dict[str, Any], planner: str, criterion: str, start: int, stop: int):
    """One Dask task: runs start..stop-1 of one cell -> (MetricSums, plan seconds, run seconds,
    the worker's foxhunt version)."""
    problem = problem_from_scenario(validate_scenario(scenario_data))
    res = simulate(problem, planner, criterion, np.arange(start, stop), keep_trajectories=False)
    return res.sums, res.plan_seconds, res.run_seconds, __version__


def _chunk_result(future: Any, cell: Cell):
    """A finished task's result; a worker that cannot run foxhunt, or runs another version, is an error."""
    try:
        sums, plan_s, run_s, version = future.result()
    except ImportError as exc:
        raise SweepError(
            f"a task of cell {cell.key} ({cell.label}) failed on a worker: {exc} "
            f"(is foxhunt {__version__} installed on every worker?)"
        ) from None
    if version != __version__:
        raise SweepError(
            f"a worker runs foxhunt {version}, this is foxhunt {__version__}: install the same version on every worker"
        )
    return sums, plan_s, run_s


def usable_cores() -> int:
    """The cores this process may run on (its CPU affinity, where the OS tells)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


@contextlib.contextmanager
def dask_client(scheduler: str | None = None, workers: int | None = None) -> Iterator[Any]:
    """A dask.distributed Client: to the scheduler at `scheduler`, or on a new LocalCluster of
    `workers` single-threaded worker processes (default: one per core). The local workers exit
    when this process does, even on SIGKILL: distributed's worker processes watch a pipe from
    their parent and exit when it closes (distributed.process.AsyncProcess)."""
    distributed = files.optional_import("distributed", "cluster", "foxhunt sweep")
    if scheduler is not None:
        try:
            client = distributed.Client(scheduler, timeout=CONNECT_TIMEOUT)
        except (OSError, TimeoutError, ValueError) as exc:
            raise SweepError(f"cannot connect to the Dask scheduler at {scheduler}: {exc}") from None
        with client:
            yield client
        return
    cluster = client = None
    try:
        with _signals_held(ignore_sigint=True):
            cluster = local_cluster(workers)
            client = distributed.Client(cluster)
        yield client
    finally:
        with _signals_held(ignore_sigint=False):
            if client is not None:
                client.close()
            if cluster is not None:
                cluster.close()


def local_cluster(workers: int | None = None, processes: bool = True) -> Any:
    """A distributed.LocalCluster of `workers` single-threaded workers (default: one per core),
    quiet below ERROR, without a dashboard: the scheduler's HTTP server (which it starts all the
    same) on a free loopback port, as its default port 8787 is taken by any other Dask on the
    machine and distributed then warns."""
    distributed = files.optional_import("distributed", "cluster", "foxhunt sweep")
    return distributed.LocalCluster(
        n_workers=workers,
        threads_per_worker=1,
        processes=processes,
        dashboard_address="127.0.0.1:0",
        scheduler_kwargs={"dashboard": False},
        silence_logs=logging.ERROR,
    )


@contextlib.contextmanager
def _signals_held(ignore_sigint: bool) -> Iterator[None]:
    """Hold SIGTERM and SIGINT while distributed starts or closes the local cluster, and deliver
    a held one (to the handler from before) when the block ends.

    Why: interrupted inside LocalCluster's start, a worker is left half-started, and distributed's
    own close of the cluster at exit fails on it with a traceback. With `ignore_sigint`, SIGINT is
    ignored instead: the worker processes started meanwhile inherit that, so a Ctrl-C at the
    terminal (sent to the whole process group) stops the sweep, which then shuts the cluster down,
    instead of printing a traceback per worker.
    """
    if threading.current_thread() is not threading.main_thread():  # signal handlers only there
        yield
        return
    held: list[int] = []
    kinds = (signal.SIGTERM, signal.SIGINT)
    previous = {s: signal.getsignal(s) for s in kinds}
    signal.signal(signal.SIGTERM, lambda signum, _frame: held.append(signum))
    signal.signal(signal.SIGINT, signal.SIG_IGN if ignore_sigint else (lambda signum, _frame: held.append(signum)))
    try:
        yield
    finally:
        for s, handler in previous.items():
            signal.signal(s, signal.SIG_DFL if handler is None else handler)  # None: set outside Python
    if held:
        signal.raise_signal(held[0])


def _cell_dir(out: Path, cell: Cell) -> Path:
    return out / "cells" / cell.key


def _load_finished(out: Path, cell: Cell) -> dict | None:
    """The stored record of a finished cell, or None if it is not (completely) there."""
    d = _cell_dir(out, cell)
    try:
        record = json.loads((d / "cell.json").read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    if record.get("key") != cell.key or not (d / "metrics.csv").is_file():
        return None
    return record


def _store(out: Path, cell: Cell, sums: metrics.MetricSums, plan_s: float, run_s: float) -> dict:
    """Write a finished cell: metrics.csv, then cell.json (its presence marks the cell done)."""
    problem = problem_from_scenario(cell.scenario)
    res = SimResult(cell.planner, cell.criterion, np.arange(cell.runs), sums, plan_s, run_s)
    d = _cell_dir(out, cell)
    files.write_metrics_csv(d / "metrics.csv", sums.table(problem.dt))
    record = {
        "key": cell.key,
        "version": __version__,
        "values": cell.values,
        "label": cell.label,
        "planner": cell.planner,
        "criterion": cell.criterion,
        "runs": cell.runs,
        "seed": cell.scenario.seed,
        "scenario": cell.scenario.to_dict(),
        "summary": study_row(res, problem),
    }
    files.write_json(d / "cell.json", record)
    return record


def _tasks(todo: list[Cell], chunk_size: int) -> Iterator[tuple[Cell, dict[str, Any], range]]:
    """(cell, its scenario data, chunk of runs) of every task, made as they are submitted."""
    for cell in todo:
        data = cell.scenario.model_dump()
        for chunk in run_chunks(cell.runs, chunk_size):
            yield cell, data, chunk


def unfinished(sweep: Sweep, out: Path) -> list[Cell]:
    """The cells (one per key) not yet stored in `out`."""
    unique = {c.key: c for c in sweep.cells}
    return [c for c in unique.values() if _load_finished(out, c) is None]


@dataclass
class SweepRun:
    records: list[dict]  # one per cell, in the sweep's order
    computed: int  # cells computed now
    reused: int  # cells found finished in DIR
    seconds: float


def run_sweep(
    sweep: Sweep,
    out: Path,
    client: Any,
    chunk_size: int = DEFAULT_CHUNK,
    progress: bool = True,
) -> SweepRun:
    """Compute the cells not yet in `out` on `client` (a dask.distributed Client; None will do
    when every cell is done), then write sweep.csv, sweep.json and the figures; all holding
    `out`'s lock (`files.locked_folder`), so that a second sweep into `out` is refused."""
    with files.locked_folder(out):
        return _run_sweep(sweep, out, client, chunk_size, progress)


def _run_sweep(sweep: Sweep, out: Path, client: Any, chunk_size: int, progress: bool) -> SweepRun:
    t_start = time.perf_counter()
    unique = {c.key: c for c in sweep.cells}
    records = {k: r for k, c in unique.items() if (r := _load_finished(out, c)) is not None}
    todo = [c for k, c in unique.items() if k not in records]
    if todo and client is None:
        raise ValueError("run_sweep: cells to compute but no client")
    as_completed = files.optional_import("distributed", "cluster", "foxhunt sweep").as_completed if todo else None

    owner: dict[str, tuple[Cell, int]] = {}
    pending = {c.key: len(run_chunks(c.runs, chunk_size)) for c in todo}
    acc: dict[str, list] = {}
    total = sum(c.runs * c.scenario.steps for c in todo)
    tasks = _tasks(todo, chunk_size)
    # A window of tasks on the cluster at a time, topped up as they finish: any number of runs
    # or cells takes bounded memory here and on the scheduler (not one future per chunk up front).
    window = 4 * max(1, sum(client.nthreads().values())) if todo else 0
    running = as_completed() if as_completed is not None else None

    def submit_next() -> None:
        item = next(tasks, None)
        if item is not None:
            cell, data, chunk = item
            f = client.submit(
                run_chunk,
                data,
                cell.planner,
                cell.criterion,
                chunk.start,
                chunk.stop,
                # the key names the computation: one already on the cluster is the same result
                key=f"foxhunt-{cell.key}-{chunk.start}-{chunk.stop}",
                pure=False,
            )
            owner[f.key] = (cell, len(chunk))
            assert running is not None  # there are tasks, so distributed was imported
            running.add(f)

    for _ in range(window):
        submit_next()
    with progress_report(total, progress, "foxhunt sweep", f"{len(todo)} cells x {sweep.runs} runs", "run-step") as bar:
        for f in running if running is not None else ():
            cell, size = owner.pop(f.key)
            sums, plan_s, run_s = _chunk_result(f, cell)
            f.release()
            submit_next()
            a = acc.setdefault(cell.key, [None, 0.0, 0.0])
            a[0] = sums if a[0] is None else a[0].merge(sums)  # exact: any order gives the same bits
            a[1] += plan_s
            a[2] += run_s
            pending[cell.key] -= 1
            if pending[cell.key] == 0:
                records[cell.key] = _store(out, cell, *acc.pop(cell.key))
            bar.update(size * cell.scenario.steps)

    ordered = [records[c.key] for c in sweep.cells]
    # The finished cells stay in DIR/cells (resumable); the table, sweep.json and the figures
    # appear together or not at all.
    with files.staged_folder(out) as stage:
        write_table(stage.dir / "sweep.csv", sweep, ordered)
        write_figures(stage.dir, sweep, ordered)
        seconds = time.perf_counter() - t_start
        files.write_json(
            stage.dir / "sweep.json",
            {
                "version": __version__,
                "sweep_file": str(sweep.path),
                "runs": sweep.runs,
                "varied_keys": sweep.keys,
                "configs": [label(p, c) for p, c in sweep.configs],
                "cells": len(sweep.cells),
                "computed": len(todo),
                "reused": len(unique) - len(todo),
                "chunk_size": chunk_size,
                "run_time": seconds,
            },
        )
    return SweepRun(ordered, len(todo), len(unique) - len(todo), seconds)


# --------------------------------------------------------------------------- outputs

TABLE_COLUMNS = (
    "label",
    "planner",
    "criterion",
    "runs",
    "seed",
    "final_rmse",
    "final_bound",
    "final_anees",
    "final_mean_sqrt_trace_p",
    metrics.first_time_key(RMSE_THRESHOLD),
    "infeasible_run_steps",
)


def table_header(sweep: Sweep) -> list[str]:
    return ["cell", *sweep.keys, *TABLE_COLUMNS, "metrics_file"]


def _scalar(v: Any) -> Any:
    return v if isinstance(v, (int, float, str)) and not isinstance(v, bool) else json.dumps(v)


def write_table(path: Path, sweep: Sweep, records: list[dict]) -> Path:
    """sweep.csv: one row per cell (no timings, so it has the same bytes on any cluster)."""
    rows = []
    for r in records:
        s = r["summary"]
        row = [r["key"], *(_scalar(r["values"][k]) for k in sweep.keys)]
        row += [r["label"], r["planner"], r["criterion"], r["runs"], r["seed"]]
        row += [s[c] if s[c] is not None else "" for c in TABLE_COLUMNS[5:]]
        rows.append([*row, f"cells/{r['key']}/metrics.csv"])
    return files.write_csv(path, table_header(sweep), rows)


def figure_name(key: str) -> str:
    return "final_vs_" + re.sub(r"[^A-Za-z0-9._-]", "_", key) + ".png"


LINE_STYLES = ("-", "--", ":", "-.")

# The unit of every scenario key that has one (docs/reference/scenario.md), for the figures' x labels;
# keys are written without UAV indices ("uav[2].speed" -> "uav.speed").
KEY_UNITS = {
    "duration": "s",
    "dt": "s",
    "propagation_speed": "m/s",
    "emitter.position": "m",
    "emitter.altitude": "m",
    "emitter.latlon": "deg",
    "prior.mean": "m",
    "prior.latlon": "deg",
    "prior.std": "m",
    "prior.covariance": "m^2",
    "prior.altitude": "m",
    "prior.altitude_std": "m",
    "measurement.sigma_toa": "s",
    "measurement.outlier_delay": "s",
    "measurement.reference_range": "m",
    "measurement.clock_offset_std": "s",
    "measurement.clock_drift_std": "s/sqrt(s)",
    "reference.position": "m",
    "reference.altitude": "m",
    "reference.sigma_toa": "s",
    "uav.position": "m",
    "uav.altitude": "m",
    "uav.latlon": "deg",
    "uav.heading": "deg",
    "uav.speed": "m/s",
    "uav.max_turn_rate": "deg/s",
    "uav.position_std": "m",
    "uav.position_bias_std": "m",
    "uav.position_bias_tau": "s",
    "constraints.standoff": "m",
    "constraints.min_separation": "m",
    "constraints.max_separation": "m",
    "constraints.area": "m",
    "estimator.process_noise": "m^2/s",
    "estimator.tolerance": "m",
    "origin.latitude": "deg",
    "origin.longitude": "deg",
    "origin.altitude": "m",
}


def axis_label(key: str) -> str:
    """A varied key with its unit, e.g. 'measurement.sigma_toa [s]'; the key alone if it has none."""
    unit = KEY_UNITS.get(re.sub(r"\[\d+\]", "", key))
    return f"{key} [{unit}]" if unit else key


def figure_series(sweep: Sweep, records: list[dict], key: str):
    """What the figure of one varied key shows: x positions (n,: the values of a numeric key,
    else 0..n-1), tick labels (n,: the values as JSON, as in the legend and cell.json), series name -> (final RMSE (n,), final bound (n,)) with NaN for a missing
    cell, and styles name -> (colour index: the configuration, line style: the combination of
    the other varied keys). With no varied key (only planner/criterion), x is the configuration
    and the points are not joined."""
    labels = list(dict.fromkeys(r["label"] for r in records))
    others = [k for k in sweep.keys if k != key]
    if sweep.keys:
        x_of = [json.dumps(r["values"][key]) for r in records]
        xs = sorted(set(x_of), key=lambda s: _order(json.loads(s)))
        values = [json.loads(x) for x in xs]
    else:
        x_of = [r["label"] for r in records]
        xs = values = labels
    combos = list(dict.fromkeys(tuple(json.dumps(r["values"][k]) for k in others) for r in records))
    series: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    styles: dict[str, tuple[int, str]] = {}
    for r, x in zip(records, x_of):
        combo = tuple(json.dumps(r["values"][k]) for k in others)
        name = (r["label"] if sweep.keys else "final") + "".join(f", {k}={v}" for k, v in zip(others, combo))
        if name not in series:
            series[name] = (np.full(len(xs), np.nan), np.full(len(xs), np.nan))
            styles[name] = (
                (labels.index(r["label"]), LINE_STYLES[combos.index(combo) % len(LINE_STYLES)])
                if sweep.keys
                else (0, "")
            )  # configurations side by side: markers, no line
        j = xs.index(x)
        series[name][0][j], series[name][1][j] = r["summary"]["final_rmse"], r["summary"]["final_bound"]
    numeric = all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in values)
    xpos = np.array(values, dtype=float) if numeric else np.arange(len(values), dtype=float)
    # The values' own shortest repr (json.dumps of a float is repr): no offset, no 3x10^2.
    ticks = [json.dumps(v) if numeric else str(_scalar(v)) for v in values]
    return xpos, ticks, series, styles


def write_figures(out: Path, sweep: Sweep, records: list[dict]) -> list[Path]:
    """One figure per varied key (`figure_series`): final RMSE and bound against its values."""
    from foxhunt.outputs import plots  # matplotlib: only when drawing

    paths = []
    for key in sweep.keys or ["config"]:
        xpos, ticks, series, styles = figure_series(sweep, records, key)
        fig = plots.sweep_figure(
            xpos, ticks, axis_label(key), series, styles, f"{sweep.path.name}: {sweep.runs} runs per cell"
        )
        paths.append(plots.save_figure(fig, out / figure_name(key)))
    return paths


def _order(v: Any):
    return (0, float(v), "") if isinstance(v, (int, float)) and not isinstance(v, bool) else (1, 0.0, json.dumps(v))
