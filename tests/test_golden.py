"""Pinned outputs: the files foxhunt writes for the test scenarios keep their numbers.

Every refactor must leave results alone. This test writes `trajectory.csv` (every planner,
every estimator, the gate and outliers, three UAVs, tight constraints, an [origin]),
`metrics.csv` (numpy and numba backends, chunked), `sweep.csv`, `runs.parquet` and the answers
of `foxhunt plan` and `locate.json`, through the command line only, and compares them with
`tests/golden_outputs.json.gz`: text exactly, integers exactly, floats to a stated tolerance.

Why a tolerance and not the bytes: numpy, scipy, OpenBLAS and numba pick SIMD kernels by the
CPU at run time and round the last bit of sin, exp, sums and dot products differently across
machines and releases, and the closed loop carries that bit on. foxhunt's own guarantees
(the same bits whatever the chunking, the workers or `--run-index`) hold within one
environment, and the tests of those guarantees compare bits (test_simulation, test_sweep,
test_fastloop, test_all_or_none). The tolerances below were measured: the same outputs
computed with numpy's AVX2 kernels switched off, OpenBLAS's Nehalem kernels and numba's
generic CPU (`NPY_DISABLE_CPU_FEATURES=X86_V3 OPENBLAS_CORETYPE=Nehalem NUMBA_CPU_NAME=generic`)
stay inside them by 25x or more (the iterated EKF and the `horizon` planner have their own,
ITERATED and HORIZON).

For runs.parquet the table is compared decoded (schema, key-value metadata, every value): the
file also records the writing pyarrow's version, which is not foxhunt's output.

A deliberate change of results regenerates the file: `python tests/test_golden.py --update`
(and the commit says why the numbers moved). To reproduce the published tables to the digit,
install the pinned versions: `pip install -c constraints.txt '.[test]'`.
"""

from __future__ import annotations

import csv
import gzip
import json
import logging
import math
import re
import sys
from pathlib import Path

import pytest

from _flight import SimulatedFlight, invoke, scenario_text, write_log

GOLDEN = Path(__file__).with_name("golden_outputs.json.gz")

#: A pinned float x passes when |got - x| <= RTOL * max(|x|, 1e-3 * the largest |value| of its
#: column): relative, with a floor for values that cross zero (a heading, a cross-covariance).
#: Measured across the kernels above: at most 4e-8 (25x inside), most outputs 1e-10 or less.
#: A change of code moves a result far more.
RTOL = 1e-6
#: Geodetic columns [deg]: absolute, 1e-7 deg is about 1 cm, RTOL of a 10 km position.
GEODETIC_ATOL = 1e-7
#: Floats in JSON outputs (plan's answers, locate.json, QGC .plan files), each relative to
#: max(|x|, 1): measured at most 3e-11.
TEXT_RTOL = 1e-9
#: The iterated EKF stops iterating on a threshold, so a last bit can take one iteration more:
#: measured 3e-7, pinned at 1e-5.
ITERATED = ("run/default-iekf/trajectory.csv", "run/gated-iekf/trajectory.csv")
ITERATED_RTOL = 1e-5
#: The horizon planner maximizes a flat objective with an iterative optimizer: a last-bit
#: difference moves its paths by metres (measured up to 27 m and 5 deg over 300 steps) and
#: with them the bound by up to 2e-4. Its outputs pin the estimate, covariance, criterion and
#: bound at 1e-2, and not its path columns; tests/test_search_horizon.py checks what it does.
HORIZON = (
    "run/default-horizon-A/trajectory.csv",
    "run/tight-horizon-D/trajectory.csv",
    "run/three_uav-horizon-E/trajectory.csv",
)
HORIZON_RTOL = 1e-2
_PATH_COLUMN = re.compile(r"^(uav\d+_(x|y|heading|lat|lon)|z\d+)$")
_NUMBER = re.compile(r"[-+]?(?:\d+\.\d*|\.\d+|\d+)(?:[eE][-+]?\d+)?|[-+]?(?:nan|inf)\b")


def _is_int(token: str) -> bool:
    return token.lstrip("+-").isdigit()


def _float_close(want: str, got: str, tol: float) -> bool:
    if want == got:
        return True
    if _is_int(want) or _is_int(got):
        return False  # counts, indices and flags are exact
    try:
        x, y = float(want), float(got)
    except ValueError:
        return False
    if math.isnan(x) or math.isnan(y) or math.isinf(x) or math.isinf(y):
        return False  # equal specials returned True above
    return abs(x - y) <= tol


def _as_float(cell: str) -> float | None:
    try:
        value = float(cell)
    except ValueError:
        return None
    return value if math.isfinite(value) else None


def _csv_difference(want: str, got: str, rtol: float, skip_paths: bool) -> str | None:
    a, b = list(csv.reader(want.splitlines())), list(csv.reader(got.splitlines()))
    if len(a) != len(b) or a[:1] != b[:1]:
        return f"{len(a)} rows {a[:1]} pinned, {len(b)} rows {b[:1]} written"
    header = a[0]
    for j, name in enumerate(header):
        if skip_paths and _PATH_COLUMN.match(name):
            continue
        values = [v for row in a[1:] if (v := _as_float(row[j])) is not None]
        floor = 1e-3 * max((abs(v) for v in values), default=0.0)
        for i in range(1, len(a)):
            x, y = a[i][j], b[i][j]
            if name.endswith(("_lat", "_lon")) or name in ("lat", "lon"):
                tol = GEODETIC_ATOL
            else:
                tol = rtol * max(abs(_as_float(x) or 0.0), floor)
            if not _float_close(x, y, tol):
                return f"row {i}, column {name}: {x} pinned, {y} written"
    return None


def _without_column(text: str, column: str) -> str:
    rows = list(csv.reader(text.splitlines()))
    if not rows or column not in rows[0]:
        return text
    j = rows[0].index(column)
    return "\n".join(",".join(r[:j] + r[j + 1 :]) for r in rows) + "\n"


def _text_difference(want: str, got: str) -> str | None:
    """Compare two texts token by token: the words exactly, the numbers to TEXT_RTOL."""

    def split(text: str) -> tuple[list[str], list[str]]:
        return _NUMBER.split(text), _NUMBER.findall(text)

    (words_a, nums_a), (words_b, nums_b) = split(want), split(got)
    if words_a != words_b or len(nums_a) != len(nums_b):
        diff = next((i for i, (p, q) in enumerate(zip(words_a, words_b)) if p != q), min(len(words_a), len(words_b)))
        return f"text differs near {(words_a[diff : diff + 1] or [''])[0][:60]!r} / {(words_b[diff : diff + 1] or [''])[0][:60]!r}"
    for x, y in zip(nums_a, nums_b):
        if not _float_close(x, y, TEXT_RTOL * max(abs(_as_float(x) or 0.0), 1.0)):
            return f"{x} pinned, {y} written"
    return None


#: foxhunt's version, recorded in locate.json, runs.parquet's metadata and the .plan files, is not a
#: result: it differs between a release and a checkout run uninstalled (0.0.0+unknown).
_VERSION = re.compile(r'(\\?"version\\?": \\?")[^"\\]*')
#: sweep.csv's `cell` is a digest of the cell's identity, foxhunt's version included.
_UNPINNED_COLUMNS = {"sweep/sweep.csv": ("cell", "metrics_file")}


def first_difference(name: str, want: str, got: str) -> str | None:
    """Where output `name` as written (`got`) leaves its pinned text (`want`), or None."""
    want, got = _VERSION.sub(r"\1*", want), _VERSION.sub(r"\1*", got)
    for column in _UNPINNED_COLUMNS.get(name, ()):
        want, got = _without_column(want, column), _without_column(got, column)
    if want == got:
        return None
    if name.endswith(".csv"):
        rtol = HORIZON_RTOL if name in HORIZON else ITERATED_RTOL if name in ITERATED else RTOL
        return _csv_difference(want, got, rtol, skip_paths=name in HORIZON)
    if name.endswith(".parquet"):  # metadata and schema, then the table as CSV
        # the schema's text ends in an abridged copy of the metadata (compared whole on the line before)
        want, got = (re.sub(r" \| -- schema metadata --.*", "", t) for t in (want, got))
        head_a, head_b = want.split("\n", 2), got.split("\n", 2)
        return _text_difference("\n".join(head_a[:2]), "\n".join(head_b[:2])) or _csv_difference(
            head_a[2], head_b[2], RTOL, skip_paths=False
        )
    return _text_difference(want, got)


GATED = """
[estimator]
method = "{method}"
gate = 0.999
gate_patience = 5
process_noise = 0.01
"""
EKF = '[estimator]\nmethod = "ekf"\n'
OUTLIERS = "outlier_fraction = 0.05\noutlier_delay = 1.0e-6\n"

SWEEP = """
scenario = "default"
runs = 5
seed = 3

[set]
duration = 20.0
"estimator.method" = "ekf"

[grid]
"measurement.sigma_toa" = [1e-8, 3e-8]
planner = ["gradient", "toward"]
criterion = ["D", "E"]
"""


def _text(path: Path) -> str:
    return path.read_text(encoding="utf-8")


def _parquet_text(path: Path) -> str:
    """The decoded table as CSV (header, then one line per row) after its key-value metadata.

    The file's bytes also record the writing pyarrow's version, which is not foxhunt's output."""
    import pyarrow.parquet as pq

    table = pq.read_table(path)
    meta = json.dumps({k.decode(): v.decode() for k, v in (table.schema.metadata or {}).items()}, sort_keys=True)
    lines = [meta, str(table.schema).replace("\n", " | "), ",".join(table.column_names)]
    columns = [table.column(name).to_pylist() for name in table.column_names]
    lines += [",".join(repr(v) if isinstance(v, float) else str(v) for v in row) for row in zip(*columns)]
    return "\n".join(lines) + "\n"


def _scenario(folder: Path, name: str, text: str) -> str:
    path = folder / f"{name}.toml"
    path.write_text(text, encoding="utf-8")
    return str(path)


def _gated(method: str, outliers: bool, duration: float = 120.0) -> str:
    text = scenario_text(duration)
    if outliers:
        text = text.replace("sigma_toa = 1e-8          # s\n", "sigma_toa = 1e-8\n" + OUTLIERS)
        assert OUTLIERS in text
    return text + GATED.format(method=method)


def _run(folder: Path, name: str, argv: list[str], files=("trajectory.csv",)) -> dict[str, str]:
    out = folder / name
    code, _, err = invoke(["run", *argv, "--out", str(out)])
    assert code == 0, err
    return {f"run/{name}/{f}": _text(out / f) for f in files}


def _montecarlo(folder: Path, name: str, argv: list[str], parquet: bool = False) -> dict[str, str]:
    out = folder / name
    extra = ["--save-runs"] if parquet else []
    code, _, err = invoke(["montecarlo", *argv, "--out", str(out), "--no-progress", *extra])
    assert code == 0, err
    got = {f"montecarlo/{name}/{p.parent.name}/metrics.csv": _text(p) for p in sorted(out.glob("*/metrics.csv"))}
    if parquet:
        got[f"montecarlo/{name}/runs.parquet"] = _parquet_text(out / "runs.parquet")
    return got


def _sweep(folder: Path) -> dict[str, str]:
    import distributed

    from foxhunt.apps import sweep as sweeps

    path = folder / "sweep.toml"
    path.write_text(SWEEP, encoding="utf-8")
    with distributed.Client(
        processes=False, n_workers=1, threads_per_worker=1, dashboard_address=None, silence_logs=logging.ERROR
    ) as client:
        sweeps.run_sweep(sweeps.load_sweep(path), folder / "sweep", client, chunk_size=2, progress=False)
    return {"sweep/sweep.csv": _text(folder / "sweep" / "sweep.csv")}


def _flight_files(folder: Path) -> dict[str, str]:
    """foxhunt plan's answers to a simulated flight and locate.json of its log."""
    got = {}
    for name, extra, argv in (
        ("plan2", EKF, []),
        ("plan_pf", GATED.format(method="pf"), ["--planner", "search"]),
        ("plan_gsf", "", []),
    ):
        (folder / name).mkdir()
        flight = SimulatedFlight(folder / name, scenario_text(40.0, extra))
        lines = []
        for k in range(flight.k + 1):
            uavs = [
                {
                    "id": i + 1,
                    "x": float(flight.pos[k, i, 0]),
                    "y": float(flight.pos[k, i, 1]),
                    "heading": float(flight.heading[k, i]),
                }
                for i in range(flight.n)
            ]
            msg = {"t": float(k), "uavs": uavs, **({"toa": flight.toa(k)} if k else {})}
            lines.append(json.dumps(msg))
        lines.insert(3, '{"uavs": 7}')  # an error line changes nothing
        code, out, err = invoke(["plan", str(flight.scenario), *argv], stdin="\n".join(lines) + "\n")
        assert code == 0, err
        got[f"plan/{name}"] = out
        log = write_log(folder / name / "log.csv", flight.log_rows())
        bare = ["--sigma-toa", "1e-8"] + (["--estimator", "ekf"] if name == "plan2" else [])
        for how, opts in (("scenario", ["--scenario", str(flight.scenario)]), ("bare", bare)):
            out_dir = folder / name / f"locate_{how}"
            code, _, err = invoke(["locate", str(log), *opts, "--out", str(out_dir)])
            assert code == 0, err
            data = json.loads((out_dir / "locate.json").read_text())
            data.pop("log")  # the temporary path
            got[f"locate/{name}/{how}"] = json.dumps(data, sort_keys=True, indent=1) + "\n"
    return got


def compute(folder: Path) -> dict[str, str]:
    """Every output; those pinned before the default estimator changed to gsf run the
    EKF by name and keep their digests, apart from the resolved scenario they record."""
    got: dict[str, str] = {}
    ekf = ["--estimator", "ekf"]
    for planner, crit in (
        ("gradient", "D"),
        ("gradient", "A"),
        ("gradient", "E"),
        ("search", "D"),
        ("horizon", "A"),
        ("straight", "D"),
        ("toward", "D"),
        ("orbit", "D"),
    ):
        got |= _run(folder, f"default-{planner}-{crit}", ["default", "--planner", planner, "--criterion", crit, *ekf])
    got |= _run(folder, "default-run7", ["default", "--run-index", "7", "--seed", "11", *ekf])
    for planner, crit in (("gradient", "E"), ("horizon", "D"), ("search", "A")):
        got |= _run(folder, f"tight-{planner}-{crit}", ["tight", "--planner", planner, "--criterion", crit, *ekf])
    for planner, crit in (("gradient", "D"), ("search", "A"), ("horizon", "E")):
        got |= _run(
            folder, f"three_uav-{planner}-{crit}", ["three_uav", "--planner", planner, "--criterion", crit, *ekf]
        )
    for est in ("iekf", "ukf", "pf", "gsf"):
        got |= _run(folder, f"default-{est}", ["default", "--estimator", est])
    got |= _run(folder, "three_uav-gsf", ["three_uav", "--estimator", "gsf"])
    for est in ("ekf", "iekf", "pf", "gsf"):
        got |= _run(folder, f"gated-{est}", [_scenario(folder, f"gated-{est}", _gated(est, outliers=True))])
    got |= _run(folder, "gated-clean-ukf", [_scenario(folder, "gated-clean", _gated("ukf", outliers=False))])
    geo = _scenario(folder, "geo", scenario_text(300.0))
    got |= _run(folder, "geo", [geo, "--qgc-plan", *ekf], files=("trajectory.csv", "uav1.plan", "uav2.plan"))

    got |= _montecarlo(
        folder,
        "mc-default",
        [
            "default",
            "--runs",
            "12",
            "--chunk-size",
            "5",
            "--planner",
            "gradient",
            "search",
            "toward",
            "--criterion",
            "D",
            "E",
            *ekf,
        ],
        parquet=True,
    )
    got |= _montecarlo(folder, "mc-geo", [geo, "--runs", "3", "--planner", "gradient", *ekf], parquet=True)
    got |= _montecarlo(
        folder,
        "mc-gsf",
        ["default", "--runs", "12", "--chunk-size", "5", "--planner", "gradient", "toward"],
        parquet=True,
    )
    got |= _montecarlo(folder, "mc-gated-pf", [_scenario(folder, "mc-gated", _gated("pf", True, 60.0)), "--runs", "4"])
    got |= _montecarlo(
        folder,
        "mc-gated-ekf",
        [_scenario(folder, "mc-gated-ekf", _gated("ekf", True, 120.0)), "--runs", "40", "--chunk-size", "16"],
    )
    got |= _montecarlo(folder, "mc-three", ["three_uav", "--runs", "6", "--planner", "gradient", "orbit", *ekf])
    got |= _montecarlo(
        folder, "mc-tight", ["tight", "--runs", "4", "--planner", "gradient", "straight", "--criterion", "A", *ekf]
    )
    got |= _montecarlo(
        folder,
        "mc-numba",
        ["default", "--runs", "300", "--backend", "numba", "--planner", "gradient", "--criterion", "D", "A", "E", *ekf],
    )
    got |= _montecarlo(
        folder, "mc-numba-tight", ["tight", "--runs", "12", "--backend", "numba", "--planner", "gradient", *ekf]
    )
    got |= _sweep(folder)
    got |= _flight_files(folder)
    return got


PINNED = "k,est_x,cov_xy,uav1_x,uav1_lat,flags\n0,6000.0,2500.0,10.0,47.1,\n1,6001.25,-0.5,20.0,47.2,gated\n"


@pytest.mark.parametrize(
    ("name", "edit", "passes"),
    [
        ("run/x/trajectory.csv", ("6001.25", "6001.2500001"), True),  # 1.6e-11 relative
        ("run/x/trajectory.csv", ("6001.25", "6001.26"), False),
        ("run/x/trajectory.csv", ("-0.5,", "-0.5000002,"), True),  # near zero: the column's floor
        ("run/x/trajectory.csv", ("-0.5,", "-0.51,"), False),
        ("run/x/trajectory.csv", ("47.2,", "47.20000001,"), True),  # 1 mm
        ("run/x/trajectory.csv", ("47.2,", "47.200001,"), False),  # 11 cm
        ("run/x/trajectory.csv", ("1,6001", "2,6001"), False),  # an index is exact
        ("run/x/trajectory.csv", ("gated", "lost"), False),
        ("run/x/trajectory.csv", ("flags", "flag"), False),
        ("run/x/trajectory.csv", ("2500.0", "nan"), False),
        ("run/default-horizon-A/trajectory.csv", ("20.0,", "25.0,"), True),  # horizon's path is not pinned
        ("run/default-horizon-A/trajectory.csv", ("6001.25", "6101.25"), False),
        ("run/default-iekf/trajectory.csv", ("6001.25", "6001.26"), True),  # 1.7e-6
        ("run/default-iekf/trajectory.csv", ("6001.25", "6001.5"), False),
        ("plan/x", ("6001.25", "6001.2500000001"), True),
        ("plan/x", ("6001.25", "6001.2501"), False),
        ("plan/x", ("gated", "lost"), False),
    ],
)
def test_the_comparison_takes_rounding_and_catches_a_change(name, edit, passes):
    got = PINNED.replace(*edit)
    assert got != PINNED
    assert (first_difference(name, PINNED, got) is None) is passes


def test_the_version_and_the_sweep_cells_digest_are_not_results():
    pinned = '{"version": "0.1.0", "method": "gsf"}\n'
    assert first_difference("locate/x", pinned, pinned.replace("0.1.0", "0.0.0+unknown")) is None
    assert first_difference("locate/x", pinned, pinned.replace("gsf", "ekf")) is not None
    sweep = "cell,planner,final_rmse,metrics_file\nb5d42963,gradient,1.5,cells/b5d42963/metrics.csv\n"
    assert first_difference("sweep/sweep.csv", sweep, sweep.replace("b5d42963", "017841c8")) is None
    assert first_difference("sweep/sweep.csv", sweep, sweep.replace("1.5", "1.6")) is not None


def load_golden() -> dict[str, str]:
    return json.loads(gzip.decompress(GOLDEN.read_bytes()).decode("utf-8"))


@pytest.mark.slow
def test_outputs_keep_their_numbers(tmp_path):
    expected = load_golden()
    got = compute(tmp_path)
    assert sorted(got) == sorted(expected), "the set of pinned outputs changed"
    changed = [f"{name}: {why}" for name in expected if (why := first_difference(name, expected[name], got[name]))]
    assert not changed, f"{len(changed)} outputs changed:\n" + "\n".join(changed)


if __name__ == "__main__":  # python tests/test_golden.py --update
    import tempfile

    if sys.argv[1:] != ["--update"]:
        sys.exit("usage: python tests/test_golden.py --update")
    with tempfile.TemporaryDirectory() as tmp:
        outputs = compute(Path(tmp))
    # mtime 0: the same outputs give the same file
    data = json.dumps(outputs, indent=0, sort_keys=True).encode("utf-8")
    GOLDEN.write_bytes(gzip.compress(data, compresslevel=9, mtime=0))
    print(f"{len(outputs)} outputs -> {GOLDEN} ({GOLDEN.stat().st_size} bytes)")
