"""Progress off a terminal: plain lines on stderr every few seconds of a fake clock, none for short
work or with --no-progress; tqdm's bar stays for a terminal."""

from __future__ import annotations

import io as stdio
import re

import pytest

from _flight import SimulatedFlight, invoke, scenario_text, write_log
from foxhunt.apps import progress


class FakeTime:
    """progress's `time`: monotonic() advances `tick` seconds per call."""

    def __init__(self, tick: float):
        self.now, self.tick = 1000.0, tick

    def monotonic(self) -> float:
        self.now += self.tick
        return self.now


class Terminal(stdio.StringIO):
    def isatty(self) -> bool:
        return True


def test_plain_lines_every_few_seconds_and_one_at_the_end(monkeypatch):
    monkeypatch.setattr(progress, "time", FakeTime(1.0))  # one second per update
    err = stdio.StringIO()
    with progress.progress(40, True, "foxhunt run", "run 0", file=err) as bar:
        for _ in range(12):
            bar.update(1)
    lines = err.getvalue().splitlines()
    assert lines == [
        "foxhunt run: step 5/40 (12 %), 5 s elapsed",
        "foxhunt run: step 10/40 (25 %), 10 s elapsed",
        "foxhunt run: step 12/40 (30 %), 13 s elapsed",
    ]
    bar.close()  # again: nothing more
    assert err.getvalue().splitlines() == lines


def test_short_work_and_no_progress_write_nothing(monkeypatch):
    monkeypatch.setattr(progress, "time", FakeTime(0.01))
    err = stdio.StringIO()
    with progress.progress(300, True, "foxhunt run", "run 0", file=err) as bar:
        for _ in range(300):  # 3 s in all
            bar.update(1)
    monkeypatch.setattr(progress, "time", FakeTime(100.0))
    with progress.progress(300, False, "foxhunt run", "run 0", file=err) as bar:
        for _ in range(300):
            bar.update(1)
    assert err.getvalue() == ""


def test_a_terminal_gets_tqdms_bar(monkeypatch):
    monkeypatch.setattr(progress, "time", FakeTime(100.0))
    tty = Terminal()
    with progress.progress(3, True, "foxhunt run", "run 0", file=tty) as bar:
        bar.update(3)
    assert "\r" in tty.getvalue() and "run 0" in tty.getvalue() and "elapsed" not in tty.getvalue()


STEP_LINE = re.compile(r"foxhunt run: step (\d+)/12 \(\d+ %\), (\d+) s elapsed")
MC_LINE = re.compile(r"foxhunt montecarlo: run-step (\d+)/36 \(\d+ %\), (\d+) s elapsed")


@pytest.mark.parametrize("command, pattern", [(["run"], STEP_LINE), (["montecarlo", "--runs", "3"], MC_LINE)])
def test_a_command_off_a_terminal_reports_progress_in_plain_lines(tmp_path, monkeypatch, command, pattern):
    # Seconds of a fake clock: each progress call is 2 s, so a 12-step run "takes" 26 s.
    path = tmp_path / "s.toml"
    path.write_text(scenario_text(12.0), encoding="utf-8")
    monkeypatch.setattr(progress, "time", FakeTime(2.0))
    code, _, err = invoke([command[0], str(path), *command[1:], "--out", str(tmp_path / "a"), "--planner", "straight"])
    assert code == 0
    lines = err.splitlines()
    assert lines and all(pattern.fullmatch(line) for line in lines), err
    done = [int(pattern.fullmatch(line)[1]) for line in lines]
    assert done == sorted(done) and done[-1] == (12 if command == ["run"] else 36) and len(lines) >= 3, lines
    code, _, err = invoke(
        [command[0], str(path), *command[1:], "--out", str(tmp_path / "b"), "--planner", "straight", "--no-progress"]
    )
    assert code == 0 and err == ""


def test_locate_off_a_terminal_reports_progress_in_plain_lines(tmp_path, monkeypatch):
    flight = SimulatedFlight(tmp_path, scenario_text(12.0))
    log = write_log(tmp_path / "log.csv", flight.log_rows())
    monkeypatch.setattr(progress, "time", FakeTime(2.0))
    argv = ["locate", str(log), "--scenario", str(flight.scenario)]
    code, _, err = invoke([*argv, "--out", str(tmp_path / "a")])
    assert code == 0
    lines = err.splitlines()
    pattern = re.compile(r"foxhunt locate: emission (\d+)/12 \(\d+ %\), (\d+) s elapsed")
    assert len(lines) >= 3 and all(pattern.fullmatch(line) for line in lines), err
    assert lines[-1].startswith("foxhunt locate: emission 12/12 (100 %)")
    code, _, err = invoke([*argv, "--out", str(tmp_path / "b"), "--no-progress"])
    assert code == 0 and err == ""
