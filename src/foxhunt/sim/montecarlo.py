"""Monte Carlo studies: planner x criterion configurations over runs 0..M-1, in chunks of runs
whose metric sums merge exactly (the result has the same bits for any chunk size)."""

from __future__ import annotations

from collections.abc import Callable, Iterator, Sequence

import numpy as np

from foxhunt.planning import planners
from foxhunt.sim.loop import merge_height_results, simulate
from foxhunt.sim.problem import Problem
from foxhunt.sim.results import SimResult, Trajectories

CHUNK_MEMORY = 256 * 2**20  # bytes: what one chunk of runs may hold in arrays
MAX_CHUNK = 10_000  # runs: past a few thousand, a larger batch is no faster
MAX_RUN_INDEX = 2**63 - 1  # run indices are int64 (the arrays of indices, Parquet's run column)
MAX_RUNS = MAX_RUN_INDEX  # runs 0..MAX_RUNS-1


def configurations(planner_names: list[str], criterion_names: list[str]) -> list[tuple[str, str]]:
    """Planner x criterion pairs; a planner that ignores the criterion runs once (with the first)."""
    out: list[tuple[str, str]] = []
    for p in planner_names:
        for c in criterion_names if planners.get_planner(p).uses_criterion else criterion_names[:1]:
            if (p, c) not in out:
                out.append((p, c))
    return out


def label(planner: str, criterion: str) -> str:
    """'gradient-D', or just 'orbit' for a planner that ignores the criterion."""
    return f"{planner}-{criterion}" if planners.get_planner(planner).uses_criterion else planner


def default_chunk_size(problem: Problem, keep_trajectories: bool = False) -> int:
    """Runs per chunk: at most MAX_CHUNK, and few enough that a chunk's arrays fit in CHUNK_MEMORY.

    Per run: the TOA noise (K, N), working arrays of a step (a few hundred
    doubles per UAV), the estimator's working memory (the particle filter's particles), and
    with trajectories (K+1) rows of 4N + 14 doubles (the true position and the velocities among them).
    """
    n, kk = problem.n_uav, problem.steps
    setup = problem.estimation
    per_run = 8 * (kk * n + 256 * n) + setup.estimator().memory_per_run(setup.params)
    if keep_trajectories:
        per_run += (kk + 1) * (8 * (4 * n + 14) + 1)
    return max(1, min(MAX_CHUNK, CHUNK_MEMORY // per_run))


class RunChunks(Sequence[range]):
    """Runs 0..runs-1 in consecutive chunks of at most chunk_size, made when asked for: any
    number of runs takes no memory (a list of 1e8 ranges took gigabytes)."""

    def __init__(self, runs: int, chunk_size: int):
        if chunk_size < 1:
            raise ValueError(f"chunk_size must be at least 1, got {chunk_size}")
        self.runs, self.chunk_size = runs, chunk_size
        self._starts = range(0, runs, chunk_size)

    def __len__(self) -> int:
        return len(self._starts)

    def __getitem__(self, i):
        if isinstance(i, slice):
            return [self[j] for j in range(*i.indices(len(self)))]
        a = self._starts[i]
        return range(a, min(a + self.chunk_size, self.runs))

    def __eq__(self, other) -> bool:
        return list(self) == list(other) if isinstance(other, (list, RunChunks)) else NotImplemented

    def __repr__(self) -> str:
        return f"RunChunks({self.runs}, {self.chunk_size})"


def run_chunks(runs: int, chunk_size: int) -> RunChunks:
    """Runs 0..runs-1 in consecutive chunks of at most chunk_size (a lazy sequence of ranges)."""
    return RunChunks(runs, chunk_size)


def _chunks(runs: int, chunk_size: int, first: int) -> Iterator[range]:
    """run_chunks(runs, chunk_size), but the first chunk at most `first` runs long (0: no limit)."""
    if not first or first >= chunk_size:
        yield from run_chunks(runs, chunk_size)
        return
    head = min(first, runs)
    yield range(head)
    for r in run_chunks(runs - head, chunk_size):
        yield range(r.start + head, r.stop + head)


def montecarlo(
    problem: Problem,
    configs: list[tuple[str, str]],
    runs: int,
    keep_trajectories: bool = False,
    progress: Callable[[int], None] | None = None,
    chunk_size: int | None = None,
    on_chunk: Callable[[SimResult], None] | None = None,
    backend: str = "numpy",
    keep_first: bool = False,
) -> list[SimResult]:
    """Runs 0..runs-1 of every (planner, criterion) on common random numbers.

    The runs go in chunks of at most `chunk_size` (default: `default_chunk_size`),
    whose metric sums are merged exactly: the result has the same bits for any
    chunk size, and memory is bounded by one chunk. `on_chunk(result)` is called
    with every chunk's result, trajectories included (to stream them to a file);
    the returned results hold trajectories only with `keep_trajectories`, or with
    `keep_first` run 0's alone (a study's panel: from the first chunk, cut to the runs whose
    trajectories fit in a chunk's memory, instead of simulating run 0 again: one run alone
    costs as much as a batch of hundreds, mission's 40 % of its ten runs').
    `progress(n)` is called with the run-steps done (runs x steps, over all chunks).
    backend: see simulate (chunks with trajectories run on numpy).
    """
    with_tr = keep_trajectories or on_chunk is not None
    if chunk_size is None:
        chunk_size = default_chunk_size(problem, with_tr)
    first = default_chunk_size(problem, True) if keep_first and not with_tr else 0
    out = []
    for p, c in configs:
        # Merged as they come, so only one chunk's arrays are alive at a time.
        sums, tr_parts, plan_s, run_s, heights = None, [], 0.0, 0.0, []
        for chunk in _chunks(runs, chunk_size, first):
            step = None if progress is None else (lambda n, size=len(chunk): progress(n * size))
            panel = keep_first and chunk.start == 0  # run 0's trajectories kept
            keep = with_tr or panel
            res = simulate(problem, p, c, np.asarray(chunk), keep_trajectories=keep, progress=step, backend=backend)
            if on_chunk is not None:
                on_chunk(res)
            if res.height is not None:
                heights.append(res.height)
            sums = res.sums if sums is None else sums.merge(res.sums)
            plan_s, run_s = plan_s + res.plan_seconds, run_s + res.run_seconds
            if keep_trajectories or panel:
                tr_parts.append(res.kept_trajectories() if keep_trajectories else res.kept_trajectories().run(0))
        # concat copies: run 0's rows do not keep its chunk's arrays alive
        tr = Trajectories.concat(tr_parts) if tr_parts else None
        assert sums is not None  # runs >= 1: at least one chunk
        # the chunks cover 0..runs-1 in order: the indices are made once, not kept per chunk
        prior = problem.estimation.height
        height = merge_height_results(heights, prior.std) if heights and prior is not None else None
        out.append(SimResult(p, c, np.arange(runs), sums, plan_s, run_s, tr, height))
    return out
