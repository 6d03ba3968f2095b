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
import queue as queue_module
import signal
from collections.abc import Callable, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from typing import Any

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


def run_tasks(tasks: Sequence[Task], jobs: int, progress: Callable[[int], None] | None = None) -> list:
    """[fn(*args, progress=...) for fn, args in tasks], on min(jobs, len(tasks)) processes (here
    when that is 1). progress(n): the run-steps done, from every task."""

    def nothing(n: int) -> None:
        pass

    report = progress or nothing
    jobs = min(jobs, len(tasks))
    if jobs <= 1:
        return [fn(*args, progress=report) for fn, args in tasks]
    ctx = multiprocessing.get_context("spawn")  # not fork: the parent may hold threads (a progress bar's)
    q = ctx.Queue()
    with ProcessPoolExecutor(max_workers=jobs, mp_context=ctx, initializer=_start, initargs=(q,)) as pool:
        futures: list[Future] = [pool.submit(_call, fn, args) for fn, args in tasks]
        pending = set(futures)
        try:
            while pending:
                done, pending = wait(pending, timeout=0.1, return_when=FIRST_COMPLETED)
                for f in done:
                    f.result()  # a task's error, raised here at once
                _drain(q, report)
        except BaseException:  # a task's error, Ctrl-C or SIGTERM: the other tasks are not waited for
            for f in futures:
                f.cancel()
            for p in list(getattr(pool, "_processes", {}).values()):  # no public way before Python 3.14
                p.terminate()
            raise
        results = [f.result() for f in futures]
    _drain(q, report)
    return results


def _drain(q, report: Callable[[int], None]) -> None:
    while True:
        try:
            n = q.get_nowait()
        except queue_module.Empty:
            return
        report(n)
