"""Output files (SPEC section 6), each written atomically.

Floats are written with Python's shortest round-trip repr, so every number
read back is the double that was computed; empty cells stand for "none".
"""

from __future__ import annotations

import csv
import json
import os
import tempfile
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import IO, Any

import numpy as np

from .metrics import COLUMNS as METRICS_COLUMNS


def _read_umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


_UMASK = _read_umask()


def atomic_write(path: str | Path, write: Callable[[IO], None], binary: bool = False) -> Path:
    """Call write(file) on a temporary file beside `path`, then rename it to `path`.

    An interruption or an exception leaves no partial file under `path` (and
    removes the temporary one).
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        # mkstemp makes the file owner-only; give it the mode a plain open() would.
        os.fchmod(fd, path.stat().st_mode & 0o7777 if path.exists() else 0o666 & ~_UMASK)
        with os.fdopen(fd, "wb" if binary else "w", **({} if binary else {"newline": "", "encoding": "utf-8"})) as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise
    return path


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


def trajectory_columns(n_uav: int) -> list[str]:
    """The trajectory.csv header for N UAVs (SPEC section 6)."""
    cols = ["k", "t"]
    for i in range(1, n_uav + 1):
        cols += [f"uav{i}_x", f"uav{i}_y", f"uav{i}_z", f"uav{i}_heading"]
    cols += [f"z{j}" for j in range(2, n_uav + 1)]
    cols += ["est_x", "est_y", "cov_xx", "cov_xy", "cov_yy", "true_x", "true_y", "criterion", "bound", "flags"]
    return cols


def trajectory_rows(
    t: np.ndarray,
    positions: np.ndarray,
    altitudes: np.ndarray,
    headings: np.ndarray,
    z: np.ndarray,
    est: np.ndarray,
    cov: np.ndarray,
    truth: np.ndarray,
    criterion: np.ndarray,
    bound: np.ndarray,
    infeasible: np.ndarray,
    rejected: np.ndarray | None = None,
    restarted: np.ndarray | None = None,
) -> list[list[Any]]:
    """Rows of one run: t (K+1,), positions (K+1, N, 2), altitudes (N,), headings (K+1, N) [rad],
    z (K+1, N-1), est (K+1, 2), cov (K+1, 2, 2), truth (2,), criterion, bound, infeasible (K+1,),
    rejected, restarted (K+1,) or None. flags: space-separated words `infeasible`, `rejected` (by the
    gate), `restarted` (the estimator restarted from the prior after a gate lock-out)."""
    heading_deg = np.rad2deg(headings)
    rows = []
    for k in range(len(t)):
        row: list[Any] = [k, float(t[k])]
        for i in range(positions.shape[1]):
            row += [positions[k, i, 0], positions[k, i, 1], float(altitudes[i]), heading_deg[k, i]]
        row += list(z[k])
        row += [est[k, 0], est[k, 1], cov[k, 0, 0], cov[k, 0, 1], cov[k, 1, 1], truth[0], truth[1]]
        words = (("infeasible", infeasible), ("rejected", rejected), ("restarted", restarted))
        flags = [w for w, on in words if on is not None and on[k]]
        row += [criterion[k], bound[k], " ".join(flags)]
        rows.append(row)
    return rows


def write_metrics_csv(path: str | Path, table: dict[str, np.ndarray]) -> Path:
    """metrics.csv with the columns k, t, rmse, bound, anees, mean_sqrt_trace_p, rejected."""
    rows = zip(*(table[c] for c in METRICS_COLUMNS))
    return write_csv(path, METRICS_COLUMNS, [[int(r[0]), *map(float, r[1:])] for r in rows])


def read_csv(path: str | Path) -> tuple[list[str], list[dict[str, str]]]:
    """Header and rows (as dicts of strings) of a CSV file written here."""
    with open(path, newline="", encoding="utf-8") as f:
        reader = csv.DictReader(f)
        return list(reader.fieldnames or []), list(reader)
