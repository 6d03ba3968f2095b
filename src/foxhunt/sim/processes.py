"""Independent pieces of a study on several processes, with one progress bar.

A task is a picklable function and its arguments; the function takes a keyword `progress`, a
callable of the work done since its last call (run-steps). On more than one job the tasks run in
a pool of fresh ("spawn") processes, the longest first as given, and their progress comes back
over a queue to the caller's `progress`; the results come back in the tasks' order, so a study
gives the same numbers for any number of jobs (each task is computed whole in one process).
"""

from __future__ import annotations

import multiprocessing
import os
import signal
from collections.abc import Callable, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from typing import Any, Self

Task = tuple[Callable[..., Any], tuple]

_QUEUE: Any = None  # a worker's progress queue (set by _start)


def available_cores() -> int:
    """The cores this process may run on."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


def _start(q) -> None:
    global _QUEUE
    _QUEUE = q
    # Ctrl-C reaches the whole process group: the parent alone handles it (and ends the workers)
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def _report(n: int) -> None:
    _QUEUE.put(n)


def _call(fn: Callable[..., Any], args: tuple) -> Any:
    return fn(*args, progress=_report)


class Workers:
    """A pool of `jobs` worker processes for several `run` calls (start-up paid once), as a
    context manager; jobs <= 1: every task runs here."""

    def __init__(self, jobs: int):
        self.jobs = jobs
        self._pool: ProcessPoolExecutor | None = None
        self._queue: Any = None

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc) -> None:
        if self._pool is not None:
            if exc[0] is not None:  # an error, Ctrl-C or SIGTERM: the running tasks are not waited for
                for p in list(getattr(self._pool, "_processes", {}).values()):  # no public way before 3.14
                    p.terminate()
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None

    def run(self, tasks: Sequence[Task], progress: Callable[[int], None] | None = None) -> list:
        """[fn(*args, progress=...) for fn, args in tasks], here when jobs or len(tasks) is 1, else
        on the pool (started on first use). progress(n): the run-steps done, from every task."""

        def nothing(n: int) -> None:
            pass

        report = progress or nothing
        if self.jobs <= 1 or len(tasks) <= 1:
            return [fn(*args, progress=report) for fn, args in tasks]
        if self._pool is None:
            ctx = multiprocessing.get_context("spawn")  # not fork: the parent may hold threads (a progress bar's)
            # a SimpleQueue writes on put (no feeder thread): a task's progress is in the pipe
            # before its result comes back, so none is left over after run
            self._queue = ctx.SimpleQueue()
            self._pool = ProcessPoolExecutor(
                max_workers=self.jobs, mp_context=ctx, initializer=_start, initargs=(self._queue,)
            )
        futures: list[Future] = [self._pool.submit(_call, fn, args) for fn, args in tasks]
        pending = set(futures)
        try:
            while pending:
                done, pending = wait(pending, timeout=0.1, return_when=FIRST_COMPLETED)
                for f in done:
                    f.result()  # a task's error, raised here at once
                _drain(self._queue, report)
        except BaseException:
            for f in futures:
                f.cancel()
            raise
        results = [f.result() for f in futures]
        _drain(self._queue, report)
        return results


def _drain(q, report: Callable[[int], None]) -> None:
    while not q.empty():
        report(q.get())
