"""Shared by every test: progress reporting on a clock that stands still.

Off a terminal (as under pytest) long work writes a progress line every few seconds on stderr
(foxhunt.apps.progress); on a slow or busy machine that would put lines into the stderr of
commands that tests expect to be silent. Tests of the progress lines move the clock themselves.
"""

from __future__ import annotations

import pytest

from foxhunt.apps import progress


class _StoppedClock:
    @staticmethod
    def monotonic() -> float:
        return 0.0


@pytest.fixture(autouse=True)
def _progress_clock_stands_still(monkeypatch):
    monkeypatch.setattr(progress, "time", _StoppedClock())
