"""The --out folder on any file system and for one writer at a time: staging inside DIR (no rename
across devices), DIR's lock (a second writer refused; a killed writer's staging removed by the
next), --save-runs never replacing one of the study's own files, errors naming the paths as given."""

from __future__ import annotations

import contextlib
import os
import shutil
import signal
import subprocess
import sys
import tempfile
from pathlib import Path

import pytest

from foxhunt.apps import cli
from foxhunt.apps import sweep as sweeps
from foxhunt.sim import studies
from test_all_or_none import invoke, short_scenario

SRC = Path(cli.__file__).resolve().parents[2]
ENV = {**os.environ, "PYTHONPATH": str(SRC)}


def hidden(folder: Path) -> list[str]:
    """Staging folders, temporary files and lock files anywhere under folder."""
    return sorted(str(p) for p in folder.rglob(".*") if p.name.endswith((".tmp", ".staged", ".lock")))


def never(*args, **kwargs):
    raise AssertionError("computed although the output was refused")


@contextlib.contextmanager
def tmpfs(where: Path, options: str = ""):
    """A fresh tmpfs mounted at `where` (another file system than the tests' tmp_path), or skip."""
    where.mkdir()
    if shutil.which("mount") is None or os.geteuid() != 0:
        pytest.skip("mounting a tmpfs needs root and mount(8)")
    done = subprocess.run(
        ["mount", "-t", "tmpfs", *(["-o", options] if options else []), "tmpfs", str(where)],
        capture_output=True,
        text=True,
        check=False,
    )
    if done.returncode != 0:
        pytest.skip(f"mount -t tmpfs is not permitted here: {done.stderr.strip()}")
    try:
        assert os.stat(where).st_dev != os.stat(where.parent).st_dev
        yield where
    finally:
        subprocess.run(["umount", str(where)], check=True)


@pytest.fixture(params=["tmpfs", "symlink to /dev/shm"])
def elsewhere(request, tmp_path):
    """A folder on another file system than tmp_path: a tmpfs mounted there, or a symlink to a
    folder on /dev/shm."""
    if request.param == "tmpfs":
        with tmpfs(tmp_path / "mnt") as where:
            yield where
        return
    if not os.path.isdir("/dev/shm") or os.stat("/dev/shm").st_dev == os.stat(tmp_path).st_dev:
        pytest.skip("/dev/shm is missing or on the same file system as the tests' temporary folders")
    target = Path(tempfile.mkdtemp(dir="/dev/shm", prefix="foxhunt-test-"))
    try:
        (tmp_path / "link").symlink_to(target)
        yield tmp_path / "link"
    finally:
        shutil.rmtree(target)


# --------------------------------------------------------------------------- another file system


@pytest.mark.parametrize("sub", ["", "new/out"])
def test_run_into_another_file_system(tmp_path, elsewhere, sub):
    """The staging folder beside DIR was on the parent's file system: 'Invalid cross-device link'
    after the whole run (a mount point, or a symlink to another disk)."""
    out = elsewhere / sub if sub else elsewhere
    code, _, err = invoke(["run", str(short_scenario(tmp_path)), "--out", str(out), "--no-progress"])
    assert code == 0, err
    assert {p.name for p in out.iterdir()} == {"trajectory.csv", "summary.json", "trajectory.png", "error.png"}
    assert hidden(tmp_path) == [] and hidden(out) == []


def test_montecarlo_and_its_runs_file_into_another_file_system(tmp_path, elsewhere):
    pytest.importorskip("pyarrow")
    scen = short_scenario(tmp_path)
    code, _, err = invoke(
        ["montecarlo", str(scen), "--runs", "2", "--out", str(elsewhere), "--no-progress", "--save-runs"]
    )
    assert code == 0, err
    assert (elsewhere / "runs.parquet").is_file() and (elsewhere / "summary.json").is_file()
    # --out here, --save-runs FILE on the other file system
    code, _, err = invoke(
        [
            "montecarlo",
            str(scen),
            "--runs",
            "2",
            "--out",
            str(tmp_path / "mc"),
            "--no-progress",
            "--save-runs",
            str(elsewhere / "sub" / "r.parquet"),
        ]
    )
    assert code == 0, err
    assert (elsewhere / "sub" / "r.parquet").is_file() and (tmp_path / "mc" / "summary.json").is_file()
    assert hidden(tmp_path) == [] and hidden(elsewhere) == []


class _Client:
    """A synchronous stand-in for a dask Client: each task runs when submitted."""

    def nthreads(self):
        return {"w": 1}

    def submit(self, fn, *args, key, pure):
        return _Future(key, fn(*args))


class _Future:
    def __init__(self, key, result):
        self.key, self._result = key, result

    def result(self):
        return self._result

    def release(self):
        pass


class _AsCompleted:
    def __init__(self):
        self.queue = []

    def add(self, f):
        self.queue.append(f)

    def __iter__(self):
        while self.queue:
            yield self.queue.pop(0)


def test_sweep_into_another_file_system_computes_and_reruns(tmp_path, elsewhere, monkeypatch):
    """Every cell was computed, then the table failed, on every rerun."""
    import distributed

    monkeypatch.setattr(distributed, "as_completed", _AsCompleted)
    study = sweeps.parse_sweep(
        'scenario = "default"\nruns = 2\n[set]\nduration = 6.0\n[grid]\nseed = [1, 2]\n', tmp_path / "s.toml"
    )
    out = elsewhere
    assert sweeps.run_sweep(study, out, _Client(), progress=False).computed == 2
    assert sweeps.run_sweep(study, out, None, progress=False).reused == 2
    assert (out / "sweep.csv").is_file() and (out / "sweep.json").is_file()
    assert hidden(tmp_path) == [] and hidden(out) == []


# --------------------------------------------------------------------------- one writer at a time

HOLDER = """
import sys
from foxhunt.outputs import files
with files.staged_folder(sys.argv[1]) as stage:
    (stage.dir / "half.csv").write_text("x" * 1000, encoding="utf-8")
    if len(sys.argv) > 2:
        stage.path(sys.argv[2]).write_bytes(b"y" * 3000)
    print("ready", flush=True)
    sys.stdin.read()  # holds DIR's lock until stdin closes (or the process is killed)
"""


@contextlib.contextmanager
def holder(*paths: Path):
    """Another process in the middle of writing paths[0] (and the --save-runs file paths[1])."""
    proc = subprocess.Popen(
        [sys.executable, "-c", HOLDER, *map(str, paths)],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
        env=ENV,
    )
    try:
        assert proc.stdout is not None and proc.stdout.readline() == "ready\n"
        yield proc
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.wait()
        for stream in (proc.stdin, proc.stdout):
            if stream is not None:
                stream.close()


@pytest.mark.parametrize("command", ["run", "montecarlo", "sweep"])
def test_a_second_writer_is_refused_with_one_line_naming_the_folder(tmp_path, monkeypatch, command):
    """Both writers succeeded and left a mixed folder."""
    scen, out = short_scenario(tmp_path), tmp_path / "out"
    for name in ("simulate", "montecarlo"):
        monkeypatch.setattr(studies, name, never)
    monkeypatch.setattr(sweeps, "dask_client", never)  # refused before a cluster is started
    sweep = tmp_path / "s.toml"
    sweep.write_text(f'scenario = "{scen}"\nruns = 2\n[grid]\nseed = [1, 2]\n', encoding="utf-8")
    argv = {
        "run": ["run", str(scen)],
        "montecarlo": ["montecarlo", str(scen), "--runs", "2"],
        "sweep": ["sweep", str(sweep)],
    }[command]
    with holder(out):
        code, stdout, err = invoke([*argv, "--out", str(out), "--no-progress"])
        assert code == 2 and stdout == ""
        assert len(err.splitlines()) == 1 and err.startswith(f"foxhunt: error: {out}: another foxhunt process"), err
        assert [p.name for p in out.iterdir() if not p.name.startswith(".")] == []


def test_the_lock_goes_with_its_writer_and_the_next_one_succeeds(tmp_path):
    scen, out = short_scenario(tmp_path), tmp_path / "out"
    with holder(out) as proc:
        proc.stdin.close()  # the holder ends normally: its file moves in, its lock file goes
        proc.wait()
    assert sorted(p.name for p in out.iterdir()) == ["half.csv"]
    code, _, err = invoke(["run", str(scen), "--out", str(out), "--no-progress"])
    assert code == 0 and err == ""
    assert hidden(tmp_path) == []


def test_a_killed_writers_staging_is_removed_by_the_next_writer_with_one_line(tmp_path):
    """kill -9 left .DIR.*.staged folders (15 MB after 25 s with --save-runs) that nothing removed."""
    pytest.importorskip("pyarrow")
    scen, out, runs = short_scenario(tmp_path), tmp_path / "out", tmp_path / "other" / "r.parquet"
    with holder(out, runs) as proc:
        proc.send_signal(signal.SIGKILL)  # the system releases the flock
        proc.wait()
    assert len(hidden(tmp_path)) == 4  # both staging folders, both lock files
    code, _, err = invoke(
        ["montecarlo", str(scen), "--runs", "2", "--out", str(out), "--no-progress", "--save-runs", str(runs)]
    )
    assert code == 0, err
    assert err.splitlines() == [
        (
            f"foxhunt: removed 1 unfinished staging folder (1 kB) left in {out} by a foxhunt process that ended "
            "without finishing"
        ),
        (
            f"foxhunt: removed 1 unfinished staging folder (3 kB) left in {runs} by a foxhunt process that ended "
            "without finishing"
        ),
    ]
    assert hidden(tmp_path) == [] and not (out / "half.csv").exists() and runs.is_file()


# --------------------------------------------------------------------------- --save-runs


@pytest.mark.parametrize(
    "name",
    [
        "summary.json",
        "gradient-D/metrics.csv",
        "gradient-D",
        "summary.json/r.parquet",
        "trajectories.png",
        ".foxhunt.lock",
    ],
)
def test_save_runs_onto_one_of_the_studys_own_files_is_refused(tmp_path, monkeypatch, name):
    """--save-runs DIR/summary.json silently replaced the summary with the runs."""
    pytest.importorskip("pyarrow")
    scen, out = short_scenario(tmp_path), tmp_path / "mc"
    out.mkdir()
    (out / "summary.json").write_text("previous\n", encoding="utf-8")
    (tmp_path / "link").symlink_to(out)  # the same file by another spelling is refused too
    monkeypatch.setattr(studies, "montecarlo", never)
    for runs_file in (out / name, tmp_path / "link" / name):
        code, stdout, err = invoke(
            ["montecarlo", str(scen), "--runs", "2", "--out", str(out), "--no-progress", "--save-runs", str(runs_file)]
        )
        assert code == 2 and stdout == ""
        assert err.splitlines() == [
            (
                f"foxhunt: error: cannot write output: [Errno 17] --save-runs would replace the "
                f"study's own {'gradient-D/metrics.csv' if 'gradient-D' in name else name.split('/')[0]} "
                f"in --out {out}: '{runs_file}'"
            )
        ], err
    assert (out / "summary.json").read_text(encoding="utf-8") == "previous\n"
    assert sorted(p.name for p in out.iterdir()) == ["summary.json"]


def test_save_runs_beside_the_studys_files_is_kept(tmp_path):
    pytest.importorskip("pyarrow")
    scen, out = short_scenario(tmp_path), tmp_path / "mc"
    for name in ("runs.parquet", "gradient-D/runs.parquet"):
        code, _, err = invoke(
            ["montecarlo", str(scen), "--runs", "2", "--out", str(out), "--no-progress", "--save-runs", str(out / name)]
        )
        assert code == 0, err
        assert (out / name).is_file() and (out / "gradient-D" / "metrics.csv").is_file()


# --------------------------------------------------------------------------- errors name --out


@pytest.mark.parametrize("sub", ["", "new"])
def test_a_read_only_out_is_named_as_given(tmp_path, monkeypatch, sub):
    """The error named the staging folder ('/.../.out.x1y2z3.staged'), not --out."""
    monkeypatch.chdir(tmp_path)
    scen = short_scenario(tmp_path)
    with tmpfs(tmp_path / "ro", "ro"):
        out = os.path.join("ro", sub) if sub else "ro"
        code, stdout, err = invoke(["run", str(scen), "--out", out, "--no-progress"])
    assert code == 2 and stdout == ""
    assert err.splitlines() == [f"foxhunt: error: cannot write output: [Errno 30] Read-only file system: '{out}'"]


def test_a_full_disk_names_the_file_in_out(tmp_path, monkeypatch):
    """ENOSPC named the temporary file in the staging folder; now the file in --out it was for."""
    monkeypatch.chdir(tmp_path)
    scen = short_scenario(tmp_path)
    with tmpfs(tmp_path / "small", "size=24k"):  # trajectory.csv fits, trajectory.png (~50 kB) does not
        code, stdout, err = invoke(["run", str(scen), "--out", "small/out", "--no-progress"])
        assert code == 2 and stdout == ""
        assert err.splitlines() == [
            ("foxhunt: error: cannot write output: [Errno 28] No space left on device: 'small/out/trajectory.png'")
        ]
        assert list((tmp_path / "small").iterdir()) == []  # not even created
