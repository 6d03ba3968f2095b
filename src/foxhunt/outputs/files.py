"""Output files (SPEC section 6), each written atomically.

Floats are written with Python's shortest round-trip repr, so every number
read back is the double that was computed; empty cells stand for "none".
"""

from __future__ import annotations

import contextlib
import csv
import errno
import fcntl
import importlib
import json
import os
import re
import shutil
import sys
import tempfile
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import IO, Any, Self

import numpy as np

from foxhunt.sim.metrics import COLUMNS as METRICS_COLUMNS
from foxhunt.sim.results import Trajectories


def _read_umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


_UMASK = _read_umask()


@contextlib.contextmanager
def atomic_open(path: str | Path, binary: bool = False) -> Iterator[IO]:
    """A temporary file beside `path`, renamed to `path` when the block ends without error.

    An interruption or an exception leaves no partial file under `path` (and
    removes the temporary one); an OSError that names no file (a full disk) is raised
    naming `path`. For files written piece by piece (`RunsWriter`).
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        # mkstemp makes the file owner-only; give it the mode a plain open() would.
        os.fchmod(fd, path.stat().st_mode & 0o7777 if path.exists() else 0o666 & ~_UMASK)
        f: IO
        with os.fdopen(fd, "wb") if binary else os.fdopen(fd, "w", newline="", encoding="utf-8") as f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException as exc:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        if isinstance(exc, OSError) and exc.errno is not None and exc.filename is None:
            # a failed write() or fsync() (a full disk) names no file: this one
            raise _renamed(exc, str(path), None) from exc
        raise


def atomic_write(path: str | Path, write: Callable[[IO], object], binary: bool = False) -> Path:
    """Call write(file) on a temporary file beside `path`, then rename it to `path`.

    An interruption or an exception leaves no partial file under `path` (and
    removes the temporary one).
    """
    with atomic_open(path, binary) as f:
        write(f)
    return Path(path)


def check_folder(out: str | Path) -> Path:
    """`out` as an output folder: raises NotADirectoryError if it exists and is not a folder."""
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise NotADirectoryError(errno.ENOTDIR, "not a folder", str(out))
    return out


def check_file(path: str | Path) -> Path:
    """`path` as an output file: raises IsADirectoryError if it is a folder (or '')."""
    path = Path(path)
    if path.is_dir():
        raise IsADirectoryError(errno.EISDIR, "a folder, not a file", str(path))
    return path


LOCK_NAME = ".foxhunt.lock"  # in an output folder while a foxhunt process writes it
_STAGED_IN_OUT = re.compile(r"\.foxhunt\.[a-z0-9_]+\.staged")  # mkdtemp's random part has no dot
_HELD: dict[tuple[str, str], int] = {}  # (real folder, lock name) -> depth, the locks this process holds


class OutputInUse(Exception):
    """Another process is writing the output folder (or file): it holds its lock."""


def _tree_size(path: Path) -> int:
    return sum(p.stat().st_size for p in path.rglob("*") if p.is_file() and not p.is_symlink())


def _remove_stale(folder: Path, pattern: re.Pattern[str], shown: Path) -> None:
    """Remove the staging folders in `folder` left by a writer that is gone (whoever holds the lock
    is the only writer, so every one there is stale) and say so in one line on stderr."""
    stale = [p for p in folder.iterdir() if pattern.fullmatch(p.name) and p.is_dir() and not p.is_symlink()]
    if not stale:
        return
    size = sum(_tree_size(p) for p in stale)
    for p in stale:
        shutil.rmtree(p, ignore_errors=True)
    amount = f"{size / 1e6:.1f} MB" if size >= 1e5 else f"{size / 1e3:.0f} kB"
    print(
        f"foxhunt: removed {len(stale)} unfinished staging folder{'s' * (len(stale) > 1)} ({amount}) "
        f"left in {shown} by a foxhunt process that ended without finishing",
        file=sys.stderr,
    )


def _open_lock(path: Path) -> int:
    try:
        return os.open(path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o666)
    except PermissionError:
        if not path.exists():
            raise
        return os.open(path, os.O_RDONLY | os.O_CLOEXEC)  # someone else's lock file still locks


def _acquire(folder: Path, name: str, shown: Path) -> tuple[int, bool]:
    """An exclusive flock on folder/name (made, and `folder` too, if missing): (its fd, whether
    `folder` was made). Raises OutputInUse if another process holds it.

    The file is removed on release, so the lock taken may be on a file already removed (or
    replaced) by the writer that just ended: then again on the file now there.
    """
    made = False
    path = folder / name
    for _ in range(100):
        if not folder.is_dir():
            try:
                folder.mkdir(parents=True)
                made = True
            except FileExistsError:
                pass
        try:
            fd = _open_lock(path)
        except FileNotFoundError:  # the folder went away between the two calls (its last writer removed it)
            continue
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            pid = os.pread(fd, 32, 0).decode("ascii", "replace").strip()
            os.close(fd)
            by = f" (pid {pid})" if pid.isdigit() else ""
            raise OutputInUse(
                f"{shown}: another foxhunt process{by} is writing it; wait for it to end or choose another output path"
            ) from None
        except BaseException:
            os.close(fd)
            raise
        try:
            now = os.stat(path)
        except FileNotFoundError:
            now = None
        mine = os.fstat(fd)
        if now is not None and (now.st_dev, now.st_ino) == (mine.st_dev, mine.st_ino):
            with contextlib.suppress(OSError):  # the pid only makes the refusal clearer
                os.ftruncate(fd, 0)
                os.pwrite(fd, f"{os.getpid()}\n".encode("ascii"), 0)
            return fd, made
        os.close(fd)
    raise OutputInUse(f"{shown}: its lock file {name} keeps being replaced by other processes")


@contextlib.contextmanager
def _guard(folder: Path, name: str, stale: re.Pattern[str], shown: Path) -> Iterator[None]:
    """Hold the lock folder/name for the block (re-entrant within this process); on taking it,
    remove the staging folders matching `stale`; on release remove the lock file, and `folder`
    if this made it and it is empty."""
    key = (os.path.realpath(folder), name)
    if key in _HELD:
        _HELD[key] += 1
        try:
            yield
        finally:
            _HELD[key] -= 1
        return
    fd, made = _acquire(folder, name, shown)
    _HELD[key] = 1
    try:
        _remove_stale(folder, stale, shown)
        yield
    finally:
        del _HELD[key]
        with contextlib.suppress(FileNotFoundError):
            os.unlink(folder / name)  # still locked: a process that opened it sees it gone and tries again
        os.close(fd)
        if made:
            with contextlib.suppress(OSError):  # not empty: something was written
                folder.rmdir()


@contextlib.contextmanager
def locked_folder(out: str | Path) -> Iterator[Path]:
    """Hold the lock of output folder `out` (DIR/.foxhunt.lock, an flock: the system releases it
    when the process ends, however it ends) for the block: another process that tries raises
    OutputInUse naming `out`. Taking it removes the staging folders of writers that are gone
    (one line on stderr). Makes `out` if missing, and removes it again at the end if still empty.
    Re-entrant within a process. File-system errors name `out`, not the lock file."""
    shown = Path(out)
    folder = Path(os.path.abspath(check_folder(out)))
    try:
        with _guard(folder, LOCK_NAME, _STAGED_IN_OUT, shown):
            yield shown
    except OSError as exc:
        raise _named(exc, lambda p: shown if Path(p) in (folder, folder / LOCK_NAME) else None) from exc


_TMP_NAME = re.compile(r"\.(.+)\.[a-z0-9_]+\.tmp")  # atomic_open's temporary names


def _named(exc: OSError, user_path: Callable[[str], Path | None]) -> OSError:
    """`exc` again with its file names as the user knows them (user_path(name), or as they are if None)."""

    def name(p: Any) -> Any:
        if not isinstance(p, (str, os.PathLike)):
            return p
        mapped = user_path(os.path.abspath(p))
        return p if mapped is None else str(mapped)

    first, second = name(exc.filename), name(exc.filename2)
    if (first, second) == (exc.filename, exc.filename2):
        return exc
    return _renamed(exc, first, second)


def _renamed(exc: OSError, filename: Any, filename2: Any) -> OSError:
    """An OSError of exc's class, errno and message naming filename (and filename2)."""
    try:
        new = type(exc)(exc.errno, exc.strerror, filename, None, filename2)
    except TypeError:  # a subclass with another signature
        new = OSError(exc.errno, exc.strerror, filename, None, filename2)
    return new.with_traceback(exc.__traceback__)


class StagedFolder:
    """Where a command writes the files that `staged_folder` moves into place at the end."""

    def __init__(self, out: Path, tmp: Path, shown: Path | None = None):
        self.out, self.dir, self.shown = out, tmp, shown or out
        self._elsewhere: list[tuple[Path, Path, Path]] = []  # (temporary, final, as given) outside `out`
        self._guards = contextlib.ExitStack()

    def path(self, final: str | Path) -> Path:
        """Where to write the file that is to end up at `final`: its place in `dir` if `final`
        is inside `out`, else in a staging folder beside `final` (the same file system), held by
        the lock `.NAME.foxhunt.lock` beside it for the rest of the block."""
        given = check_file(final)
        final = Path(os.path.abspath(given))
        try:
            return self.dir / final.relative_to(self.out)
        except ValueError:
            pass
        stale = re.compile(rf"\.{re.escape(final.name)}\.foxhunt\.[a-z0-9_]+\.staged")
        try:
            self._guards.enter_context(_guard(final.parent, f".{final.name}.foxhunt.lock", stale, given))
            tmp = Path(tempfile.mkdtemp(prefix=f".{final.name}.foxhunt.", suffix=".staged", dir=final.parent))
        except OSError as exc:
            raise _named(exc, lambda p: given if Path(p).parent == final.parent else None) from exc
        self._elsewhere.append((tmp / final.name, final, given))
        return tmp / final.name

    def user_path(self, path: str) -> Path | None:
        """The path as the user knows it of `path` (absolute) in a staging folder, else None."""
        p = Path(path)
        for base, shown in [(self.dir, self.shown)] + [(tmp.parent, given.parent) for tmp, _, given in self._elsewhere]:
            try:
                parts = list(p.relative_to(base).parts)
            except ValueError:
                continue
            if parts and (m := _TMP_NAME.fullmatch(parts[-1])):
                parts[-1] = m.group(1)
            return shown.joinpath(*parts)
        return None

    def _commit(self) -> None:
        moves = [(src, self.out / src.relative_to(self.dir)) for src in sorted(self.dir.rglob("*")) if not src.is_dir()]
        for src, dest in [*moves, *((tmp, final) for tmp, final, _ in self._elsewhere)]:
            dest.parent.mkdir(parents=True, exist_ok=True)
            if dest.is_file():  # a replaced file keeps its mode, as atomic_open does
                os.chmod(src, dest.stat().st_mode & 0o7777)
            os.replace(src, dest)

    def _discard(self) -> None:
        shutil.rmtree(self.dir, ignore_errors=True)
        for tmp, _, _ in self._elsewhere:
            shutil.rmtree(tmp.parent, ignore_errors=True)
        self._guards.close()


@contextlib.contextmanager
def staged_folder(out: str | Path) -> Iterator[StagedFolder]:
    """All of a command's output files or none: they are written into a staging folder inside
    `out` (`DIR/.foxhunt.*.staged`: the same file system, so the moves are renames), and moved
    into `out` one by one (os.replace) only when the block ends without error. An exception or an
    interruption leaves `out` as it was (not even created, if it was not there) and removes the
    staging folder; files of `out` the command does not write stay. The block holds `out`'s lock
    (`locked_folder`): a second writer is refused, and a writer killed (SIGKILL) leaves a staging
    folder that the next one removes.

    Files that belong elsewhere (e.g. --save-runs FILE) are written to `.path(final)` and
    moved with the others. Raises NotADirectoryError at once if `out` is a file. File-system
    errors name the paths as the user gave them (`out`/NAME), never the staging folder.
    """
    shown = Path(out)
    with locked_folder(out):
        out = Path(os.path.abspath(out))
        stage: StagedFolder | None = None
        try:
            stage = StagedFolder(out, Path(tempfile.mkdtemp(prefix=".foxhunt.", suffix=".staged", dir=out)), shown)
            try:
                yield stage
                stage._commit()
            finally:
                stage._discard()
        except OSError as exc:
            # mkdtemp's own error names the staging folder: that is `out` for the user
            raise _named(
                exc,
                lambda p: (
                    shown if stage is None and Path(p).parent == out else None if stage is None else stage.user_path(p)
                ),
            ) from exc


def _cell(x: Any) -> Any:
    if isinstance(x, (float, np.floating)):
        return "" if not np.isfinite(x) else repr(float(x))
    if isinstance(x, np.integer):
        return int(x)
    return x


def write_csv(path: str | Path, header: Sequence[str], rows: Sequence[Sequence[Any]]) -> Path:
    def write(f: IO) -> None:
        w = csv.writer(f, lineterminator="\n")
        w.writerow(header)
        for row in rows:
            w.writerow([_cell(x) for x in row])

    return atomic_write(path, write)


def write_json(path: str | Path, obj: Any) -> Path:
    def default(o: Any) -> Any:
        if isinstance(o, np.ndarray):
            return o.tolist()
        if isinstance(o, (np.floating, np.integer, np.bool_)):
            return o.item()
        raise TypeError(f"not JSON serializable: {type(o).__name__}")

    def write(f: IO) -> None:
        json.dump(obj, f, indent=2, default=default, allow_nan=False)
        f.write("\n")

    return atomic_write(path, write)


VELOCITY_COLUMNS = ["est_vx", "est_vy", "true_vx", "true_vy"]  # a moving emitter's, after the others [m/s]


def trajectory_columns(n_uav: int, moving: bool = False) -> list[str]:
    """The trajectory.csv header for N UAVs (SPEC section 6); a moving emitter's has VELOCITY_COLUMNS last."""
    cols = ["k", "t"]
    for i in range(1, n_uav + 1):
        cols += [f"uav{i}_x", f"uav{i}_y", f"uav{i}_z", f"uav{i}_heading"]
    cols += [f"z{j}" for j in range(2, n_uav + 1)]
    cols += ["est_x", "est_y", "cov_xx", "cov_xy", "cov_yy", "true_x", "true_y", "criterion", "bound", "flags"]
    return cols + VELOCITY_COLUMNS * moving


def moving_trajectories(tr: Trajectories) -> bool:
    """The runs of a moving emitter (their true velocity recorded; NaN for a static one)."""
    return bool(tr.true_velocity.size) and bool(np.isfinite(tr.true_velocity[:, 0]).all())


def trajectory_arrays(tr: Trajectories, t: np.ndarray, altitudes: np.ndarray) -> dict[str, np.ndarray]:
    """The trajectory.csv columns of the M runs of `tr`, each flattened to (M (K+1),), run by run.

    t (K+1,) [s], altitudes (N,) [m]; the truth is tr's, per step. Headings come out in degrees; flags as
    space-separated words `infeasible`, `rejected` (the gate rejected z_k), `restarted` (the
    estimator restarted from the prior after a gate lock-out), `degenerate` (the update was
    not finite and was skipped), `impossible` (z_k was physically impossible and never used), or "".
    """
    m, kp1, n = tr.positions.shape[:3]
    rows = m * kp1
    heading_deg = np.rad2deg(tr.headings)
    cols: dict[str, np.ndarray] = {"k": np.tile(np.arange(kp1), m), "t": np.tile(np.asarray(t, dtype=float), m)}
    for i in range(n):
        cols[f"uav{i + 1}_x"] = tr.positions[:, :, i, 0].ravel()
        cols[f"uav{i + 1}_y"] = tr.positions[:, :, i, 1].ravel()
        cols[f"uav{i + 1}_z"] = np.full(rows, float(altitudes[i]))
        cols[f"uav{i + 1}_heading"] = heading_deg[:, :, i].ravel()
    for j in range(n - 1):
        cols[f"z{j + 2}"] = tr.z[:, :, j].ravel()
    est, cov = tr.est, tr.cov
    cols["est_x"], cols["est_y"] = est[..., 0].ravel(), est[..., 1].ravel()
    cols["cov_xx"], cols["cov_xy"], cols["cov_yy"] = (
        cov[..., 0, 0].ravel(),
        cov[..., 0, 1].ravel(),
        cov[..., 1, 1].ravel(),
    )
    cols["true_x"], cols["true_y"] = tr.truth[..., 0].ravel(), tr.truth[..., 1].ravel()
    cols["criterion"], cols["bound"] = tr.criterion.ravel(), tr.bound.ravel()
    flags = np.where(tr.infeasible.ravel(), "infeasible", "").astype(object)
    for word, on in (
        ("rejected", tr.rejected),
        ("restarted", tr.restarted),
        ("degenerate", tr.degenerate),
        ("impossible", tr.impossible),
    ):
        flags = np.where(on.ravel(), np.where(flags == "", word, flags + " " + word), flags)
    cols["flags"] = flags.astype(str)
    moving = moving_trajectories(tr)
    if moving:
        cols["est_vx"], cols["est_vy"] = tr.est_velocity[..., 0].ravel(), tr.est_velocity[..., 1].ravel()
        cols["true_vx"], cols["true_vy"] = tr.true_velocity[..., 0].ravel(), tr.true_velocity[..., 1].ravel()
    assert list(cols) == trajectory_columns(n, moving)
    return cols


def trajectory_rows(tr: Trajectories, t: np.ndarray, altitudes: np.ndarray) -> list[list[Any]]:
    """The rows of trajectory.csv for the single run of `tr` (see trajectory_arrays)."""
    cols = trajectory_arrays(tr, t, altitudes)
    return [list(row) for row in zip(*(c.tolist() for c in cols.values()))]


def write_metrics_csv(path: str | Path, table: dict[str, np.ndarray]) -> Path:
    """metrics.csv with the columns k, t, rmse, bound, anees, mean_sqrt_trace_p, rejected."""
    rows = zip(*(table[c] for c in METRICS_COLUMNS))
    return write_csv(path, METRICS_COLUMNS, [[int(r[0]), *map(float, r[1:])] for r in rows])


def read_csv(path: str | Path) -> tuple[list[str], list[dict[str, str]]]:
    """Header and rows (as dicts of strings) of a CSV file written here."""
    with open(path, newline="", encoding="utf-8") as f:
        reader = csv.DictReader(f)
        return list(reader.fieldnames or []), list(reader)


class MissingDependency(ImportError):
    """An optional dependency is not installed; the message says which extra to install."""


def optional_import(module: str, extra: str, feature: str):
    """import `module`, or raise MissingDependency naming the extra that brings it."""
    try:
        return importlib.import_module(module)
    except ImportError:
        raise MissingDependency(
            f"{feature} needs the Python package {module.split('.')[0]!r}: pip install 'foxhunt[{extra}]'"
        ) from None


RUN_KEY_COLUMNS = ("config", "planner", "criterion_name", "run")


class RunsWriter:
    """Every run's trajectory into one Parquet file, streamed one row group per chunk.

    Columns: config (e.g. "gradient-D"), planner, criterion_name, run (m), then
    trajectory.csv's columns (`trajectory_columns`, and with `geodetic`
    `trajectory_geodetic_columns`) with the same values; a null
    is an empty cell of trajectory.csv (row 0's z and criterion, empty flags).
    `metadata` (JSON-ready) is stored under the key "foxhunt" of the file's
    key-value metadata. The file is written under a temporary name and renamed
    when the `with` block ends without error (atomic). Needs pyarrow.
    """

    def __init__(self, path: str | Path, n_uav: int, metadata: dict[str, Any] | None = None, geodetic: bool = False):
        self.pa = optional_import("pyarrow", "save", "--save-runs")
        self.pq = optional_import("pyarrow.parquet", "save", "--save-runs")
        self.path, self.n_uav, self.rows = Path(path), n_uav, 0
        strings = ("config", "planner", "criterion_name", "flags")
        ints = ("run", "k")
        # with an [origin], trajectory.csv's appended lat/lon columns too
        names = [
            *RUN_KEY_COLUMNS,
            *trajectory_columns(n_uav),
            *(trajectory_geodetic_columns(n_uav) if geodetic else []),
        ]
        fields = [
            (name, self.pa.string() if name in strings else self.pa.int64() if name in ints else self.pa.float64())
            for name in names
        ]
        meta = {"foxhunt": json.dumps(metadata or {}, allow_nan=False)}
        self.schema = self.pa.schema(fields, metadata=meta)

    def __enter__(self) -> Self:
        self._file_cm = atomic_open(self.path, binary=True)
        f = self._file_cm.__enter__()
        try:
            self._writer = self.pq.ParquetWriter(f, self.schema, compression="zstd")
        except BaseException:
            self._file_cm.__exit__(*sys.exc_info())
            raise
        return self

    def write(
        self, config: str, planner: str, criterion: str, run_indices: np.ndarray, columns: dict[str, np.ndarray]
    ) -> None:
        """One chunk: run_indices (M,) and `trajectory_arrays` of those runs (M (K+1) rows), with the
        geodetic columns (`trajectory_geodetic_arrays`) when the file has them."""
        pa = self.pa
        rows = len(columns["k"])
        per_run = rows // len(run_indices)
        data = {
            "config": pa.array([config] * rows, pa.string()),
            "planner": pa.array([planner] * rows, pa.string()),
            "criterion_name": pa.array([criterion] * rows, pa.string()),
            "run": pa.array(np.repeat(np.asarray(run_indices, dtype=np.int64), per_run)),
        }
        for name, values in columns.items():
            if name == "flags":
                data[name] = pa.array(values.tolist(), pa.string(), mask=values == "")
            elif values.dtype.kind == "f":
                data[name] = pa.array(values, pa.float64(), mask=~np.isfinite(values))
            else:
                data[name] = pa.array(values, pa.int64())
        self._writer.write_table(pa.table(data, schema=self.schema))
        self.rows += rows

    def __exit__(self, *exc) -> None:
        try:
            self._writer.close()  # the footer; the file itself stays open for atomic_open
        except BaseException:
            self._file_cm.__exit__(*sys.exc_info())  # removes the temporary file
            raise
        self._file_cm.__exit__(*exc)  # renames it, or removes it if the block failed


def trajectory_geodetic_columns(n_uav: int) -> list[str]:
    """Columns appended to trajectory.csv for a scenario with an [origin]: WGS-84 degrees."""
    return [f"uav{i}_{a}" for i in range(1, n_uav + 1) for a in ("lat", "lon")] + ["est_lat", "est_lon"]


def trajectory_geodetic_arrays(uav_latlon: np.ndarray, est_latlon: np.ndarray) -> dict[str, np.ndarray]:
    """Those columns of M runs, flattened run by run: uav_latlon (M, K+1, N, 2), est_latlon (M, K+1, 2) [deg]."""
    n = uav_latlon.shape[2]
    cols = {f"uav{i + 1}_{a}": uav_latlon[:, :, i, j].ravel() for i in range(n) for j, a in enumerate(("lat", "lon"))}
    cols["est_lat"], cols["est_lon"] = est_latlon[..., 0].ravel(), est_latlon[..., 1].ravel()
    assert list(cols) == trajectory_geodetic_columns(n)
    return cols


def trajectory_geodetic_values(uav_latlon: np.ndarray, est_latlon: np.ndarray) -> list[list[float]]:
    """Cells of those columns: uav_latlon (K+1, N, 2), est_latlon (K+1, 2) [deg]."""
    k = len(est_latlon)
    return np.concatenate([uav_latlon.reshape(k, -1), est_latlon], axis=1).tolist()
