"""Tests of foxhunt.io: atomic writes, exact float round trips, the trajectory.csv header (SPEC section 6)."""

from __future__ import annotations

import csv
import json
import math
import os
import stat
from typing import Any

import numpy as np
import pytest

from foxhunt.outputs import files


def listing(folder) -> set[str]:
    """Every entry of a folder, hidden ones included."""
    return set(os.listdir(folder))


def read_raw_csv(path) -> list[list[str]]:
    with open(path, newline="", encoding="utf-8") as f:
        return list(csv.reader(f))


class Boom(Exception):
    pass


# --------------------------------------------------------------------------- atomic_write


def test_atomic_write_target_appears_only_complete(tmp_path):
    target = tmp_path / "out.txt"
    seen_during_write = []

    def writer(f):
        f.write("first half, ")
        f.flush()
        seen_during_write.append(target.exists())
        f.write("second half\n")

    files.atomic_write(target, writer)
    assert seen_during_write == [False]
    assert target.read_text(encoding="utf-8") == "first half, second half\n"
    assert listing(tmp_path) == {"out.txt"}


def test_atomic_write_replaces_an_existing_file_only_when_complete(tmp_path):
    target = tmp_path / "out.txt"
    target.write_text("old content\n", encoding="utf-8")
    seen_during_write = []

    def writer(f):
        f.write("new")
        f.flush()
        seen_during_write.append(target.read_text(encoding="utf-8"))
        f.write(" content\n")

    files.atomic_write(target, writer)
    assert seen_during_write == ["old content\n"]
    assert target.read_text(encoding="utf-8") == "new content\n"
    assert listing(tmp_path) == {"out.txt"}


def test_atomic_write_writes_beside_the_target(tmp_path):
    # The temporary file must be in the target's folder (os.replace is atomic only within a file system).
    target = tmp_path / "sub" / "out.txt"
    during = []

    def writer(f):
        f.write("x")
        f.flush()
        during.append(listing(target.parent))

    files.atomic_write(target, writer)
    assert len(during[0]) == 1 and "out.txt" not in during[0]
    assert listing(target.parent) == {"out.txt"}


def test_atomic_write_failure_leaves_no_target_and_no_temporary(tmp_path):
    (tmp_path / "other.txt").write_text("unrelated", encoding="utf-8")
    before = listing(tmp_path)
    target = tmp_path / "out.txt"

    def writer(f):
        f.write("partial " * 1000)
        f.flush()
        raise Boom("midway")

    with pytest.raises(Boom):
        files.atomic_write(target, writer)
    assert not target.exists()
    assert listing(tmp_path) == before


def test_atomic_write_failure_keeps_the_old_content(tmp_path):
    target = tmp_path / "out.txt"
    target.write_text("old content\n", encoding="utf-8")
    before = listing(tmp_path)

    def writer(f):
        f.write("new partial")
        f.flush()
        raise Boom("midway")

    with pytest.raises(Boom):
        files.atomic_write(target, writer)
    assert target.read_text(encoding="utf-8") == "old content\n"
    assert listing(tmp_path) == before


def test_atomic_write_interrupt_cleans_up(tmp_path):
    target = tmp_path / "out.bin"

    def writer(f):
        f.write(b"\x00" * 4096)
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        files.atomic_write(target, writer, binary=True)
    assert listing(tmp_path) == set()


def test_atomic_write_binary_and_creates_folders(tmp_path):
    target = tmp_path / "a" / "b" / "blob.bin"
    payload = bytes(range(256)) * 3
    files.atomic_write(target, lambda f: f.write(payload), binary=True)
    assert target.read_bytes() == payload


@pytest.mark.skipif(os.name != "posix", reason="POSIX file modes")
def test_atomic_write_gives_the_permissions_of_a_normal_file(tmp_path):
    # An output file should be readable like any file the user creates (mode 0o666 & ~umask),
    # not private to the owner as a bare temporary file (0o600) is.
    umask = os.umask(0o022)
    try:
        files.atomic_write(tmp_path / "atomic.txt", lambda f: f.write("x"))
        with open(tmp_path / "plain.txt", "w") as f:
            f.write("x")
    finally:
        os.umask(umask)
    plain = stat.S_IMODE((tmp_path / "plain.txt").stat().st_mode)
    assert plain == 0o644
    assert stat.S_IMODE((tmp_path / "atomic.txt").stat().st_mode) == plain


# --------------------------------------------------------------------------- write_csv

AWKWARD = [
    0.1 + 0.2,
    1e-300,
    5e-324,  # smallest subnormal
    2.2250738585072014e-308,  # smallest normal
    1.7976931348623157e308,  # largest double
    1.0 / 3.0,
    -2.0 / 3.0,
    123456789.12345679,
    9007199254740993.0,  # 2**53 + 1 rounds to 2**53
    np.float64(0.1) * 3,
    np.float64(np.pi),
    float(np.nextafter(1.0, 2.0)),
    299792458.0 * 1e-8,
]


def test_write_csv_floats_read_back_as_the_identical_doubles(tmp_path):
    path = tmp_path / "f.csv"
    files.write_csv(path, ["a", "b"], [[v, -v] for v in AWKWARD])
    rows = read_raw_csv(path)
    assert rows[0] == ["a", "b"]
    assert len(rows) == 1 + len(AWKWARD)
    for (a, b), v in zip(rows[1:], AWKWARD):
        assert float(a) == float(v) and float(b) == -float(v), (a, b, v)


def test_write_csv_float32_reads_back_as_its_double(tmp_path):
    path = tmp_path / "f.csv"
    x = np.float32(0.1)
    files.write_csv(path, ["x"], [[x]])
    assert float(read_raw_csv(path)[1][0]) == float(x)


def test_write_csv_negative_zero_keeps_its_sign(tmp_path):
    path = tmp_path / "f.csv"
    files.write_csv(path, ["x"], [[-0.0], [np.float64(-0.0)], [0.0]])
    cells = [float(r[0]) for r in read_raw_csv(path)[1:]]
    assert cells == [0.0, 0.0, 0.0]
    assert [math.copysign(1.0, c) for c in cells] == [-1.0, -1.0, 1.0]


def test_write_csv_nan_is_an_empty_cell_and_other_cells_pass_through(tmp_path):
    path = tmp_path / "f.csv"
    files.write_csv(
        path,
        ["k", "z", "flag", "n"],
        [[0, float("nan"), "", np.int64(7)], [1, np.float64("nan"), "infeasible", 8], [2, 1.5, "", 9]],
    )
    assert read_raw_csv(path) == [
        ["k", "z", "flag", "n"],
        ["0", "", "", "7"],
        ["1", "", "infeasible", "8"],
        ["2", "1.5", "", "9"],
    ]
    # Unix line ends, no trailing blank line.
    assert path.read_bytes().endswith(b"2,1.5,,9\n") and b"\r" not in path.read_bytes()


def test_write_csv_is_atomic_when_a_row_fails(tmp_path):
    class Bad:
        def __iter__(self):
            yield 1.0
            raise Boom("bad row")

    with pytest.raises(Boom):
        rows: list[Any] = [[1.0]] * 100 + [Bad()]
        files.write_csv(tmp_path / "f.csv", ["a"], rows)
    assert listing(tmp_path) == set()


def test_write_metrics_csv_header_and_values(tmp_path):
    table = {
        "k": np.arange(3),
        "t": np.arange(3) * 0.5,
        "rmse": np.array([3.0, 0.1 + 0.2, 1e-300]),
        "bound": np.array([1.0, 2.0, 3.0]),
        "anees": np.array([1.0 / 3.0, 1.0, 2.0]),
        "mean_sqrt_trace_p": np.array([4.0, 5.0, 6.0]),
        "rejected": np.array([0.0, 0.25, 1.0]),
    }
    path = files.write_metrics_csv(tmp_path / "m" / "metrics.csv", table)
    rows = read_raw_csv(path)
    assert rows[0] == ["k", "t", "rmse", "bound", "anees", "mean_sqrt_trace_p", "rejected"]
    assert [r[0] for r in rows[1:]] == ["0", "1", "2"]
    for j, col in enumerate(rows[0][1:], start=1):
        assert [float(r[j]) for r in rows[1:]] == list(table[col])


# --------------------------------------------------------------------------- write_json


def test_write_json_numpy_values_round_trip(tmp_path):
    path = tmp_path / "s.json"
    files.write_json(path, {"a": np.float64(0.1) + 0.2, "b": np.int64(3), "c": np.array([1.5, -0.0]), "d": True})
    data = json.loads(path.read_text(encoding="utf-8"))
    assert data == {"a": 0.1 + 0.2, "b": 3, "c": [1.5, -0.0], "d": True}


def test_write_json_never_leaves_invalid_json(tmp_path):
    path = tmp_path / "s.json"
    try:
        files.write_json(path, {"x": float("nan")})
    except ValueError:
        assert listing(tmp_path) == set()  # refused: nothing half-written
    else:  # accepted: must still be strict JSON (no bare NaN)
        json.loads(path.read_text(encoding="utf-8"), parse_constant=lambda c: pytest.fail(f"non-JSON {c}"))


# --------------------------------------------------------------------------- trajectory.csv header


def test_trajectory_columns_two_uavs():
    assert files.trajectory_columns(2) == [
        "k",
        "t",
        "uav1_x",
        "uav1_y",
        "uav1_z",
        "uav1_heading",
        "uav2_x",
        "uav2_y",
        "uav2_z",
        "uav2_heading",
        "z2",
        "est_x",
        "est_y",
        "cov_xx",
        "cov_xy",
        "cov_yy",
        "true_x",
        "true_y",
        "criterion",
        "bound",
        "flags",
    ]


def test_trajectory_columns_three_uavs():
    assert files.trajectory_columns(3) == [
        "k",
        "t",
        "uav1_x",
        "uav1_y",
        "uav1_z",
        "uav1_heading",
        "uav2_x",
        "uav2_y",
        "uav2_z",
        "uav2_heading",
        "uav3_x",
        "uav3_y",
        "uav3_z",
        "uav3_heading",
        "z2",
        "z3",
        "est_x",
        "est_y",
        "cov_xx",
        "cov_xy",
        "cov_yy",
        "true_x",
        "true_y",
        "criterion",
        "bound",
        "flags",
    ]
