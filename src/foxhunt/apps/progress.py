"""Progress of long work on stderr: tqdm's bar on a terminal, plain lines off one.

Off a terminal (a log file, a pipe, a batch job) tqdm's bar is off, and a carriage-return bar
would be one endless line anyway; instead a line such as

    foxhunt run: step 340/2000 (17 %), 41 s elapsed

every REPORT_EVERY seconds, and one at the end if any was written, so that long work shows a
sign of life and short work stays silent. `progress(..., enabled=False)` (--no-progress) writes
nothing anywhere.
"""

from __future__ import annotations

import sys
import time
from typing import IO, Any, Self

REPORT_EVERY = 5.0  # s between two plain lines


class PlainProgress:
    """tqdm's update/close/context-manager interface, writing a plain line every REPORT_EVERY s."""

    def __init__(self, total: int, what: str, unit: str, file: IO[str]):
        self.total, self.what, self.unit, self.file = total, what, unit, file
        self.n = 0
        self.shown: int | None = None  # n at the last line written (None: none yet)
        self.closed = False
        self.start = self.last = time.monotonic()

    def update(self, n: int = 1) -> None:
        self.n += n
        now = time.monotonic()
        if now - self.last >= REPORT_EVERY:
            self._write(now)

    def close(self) -> None:
        if self.shown is not None and self.shown != self.n:  # long work: its last line says it ended
            self._write(time.monotonic())
        self.closed = True  # close twice, or after a with block, writes nothing more

    def _write(self, now: float) -> None:
        if self.closed:
            return
        share = f" ({100 * self.n / self.total:.0f} %)" if self.total else ""
        print(
            f"{self.what}: {self.unit} {self.n}/{self.total}{share}, {now - self.start:.0f} s elapsed",
            file=self.file,
            flush=True,
        )
        self.last, self.shown = now, self.n

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def progress(total: int, enabled: bool, what: str, desc: str, unit: str = "step", file: IO[str] | None = None) -> Any:
    """A progress reporter with tqdm's interface (update(n), close(), a context manager) on `file`
    (default stderr): tqdm's bar (labelled desc) on a terminal, PlainProgress's lines (labelled what,
    e.g. "foxhunt run") off one, a silent tqdm when not enabled."""
    from tqdm import tqdm

    file = sys.stderr if file is None else file
    isatty = getattr(file, "isatty", None)
    if enabled and not (isatty is not None and isatty()):
        return PlainProgress(total, what, unit, file)
    return tqdm(
        total=total, desc=desc, unit=unit, unit_scale=unit != "step", disable=not enabled, file=file, dynamic_ncols=True
    )
