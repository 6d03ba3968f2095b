"""What the command modules share: the parser class, argparse types, common options, the
scenario overrides and a short list of line numbers."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable

from foxhunt.estimators import ESTIMATORS
from foxhunt.planning.criteria import CRITERIA
from foxhunt.planning.planners import PLANNERS
from foxhunt.scenario import Scenario
from foxhunt.sim import MAX_RUN_INDEX, MAX_RUNS, fastloop


class Parser(argparse.ArgumentParser):
    """argparse with a one-line error (no usage dump) and exit code 2."""

    def error(self, message: str):  # argparse API
        self.exit(2, f"{self.prog}: error: {message} (see --help)\n")


def int_at_least(lo: int, hi: int | None = None) -> Callable[[str], int]:
    """argparse type: a whole number >= lo (and <= hi)."""

    def parse(text: str) -> int:
        try:
            v = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"not a whole number: {text!r}") from None
        if v < lo:
            raise argparse.ArgumentTypeError(f"must be at least {lo}, got {v}")
        if hi is not None and v > hi:
            raise argparse.ArgumentTypeError(f"must be at most {hi}, got {v}")
        return v

    return parse


def float_where(ok: Callable[[float], bool], requirement: str) -> Callable[[str], float]:
    """argparse type: a number for which ok(v) holds, else 'must be <requirement>'."""

    def parse(text: str) -> float:
        try:
            v = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
        if not ok(v):
            raise argparse.ArgumentTypeError(f"must be {requirement}, got {text}")
        return v

    return parse


positive_int, non_negative_int = int_at_least(1), int_at_least(0)
run_count, run_index = int_at_least(1, MAX_RUNS), int_at_least(0, MAX_RUN_INDEX)  # int64 run indices


def planners() -> list[str]:
    """The registered planners, sorted (read when the parser is built: a registered planner shows)."""
    return sorted(PLANNERS)


def criteria() -> list[str]:
    return sorted(CRITERIA)


def estimators() -> list[str]:
    return list(ESTIMATORS)


def add_live_overrides(p: argparse.ArgumentParser) -> None:
    """--planner, --criterion, --estimator of the live commands (plan, fly): each overrides its scenario key."""
    planners_, crits, ests = planners(), criteria(), estimators()
    p.add_argument(
        "--planner", choices=planners_, metavar="PLANNER", help=f"overrides [planner] method ({', '.join(planners_)})"
    )
    p.add_argument(
        "--criterion", choices=crits, metavar="CRITERION", help=f"overrides [planner] criterion ({', '.join(crits)})"
    )
    p.add_argument(
        "--estimator", choices=ests, metavar="ESTIMATOR", help=f"overrides [estimator] method ({', '.join(ests)})"
    )


def add_jobs_argument(p: argparse.ArgumentParser, default: int) -> None:
    p.add_argument(
        "--jobs",
        type=int_at_least(1),
        default=default,
        metavar="J",
        help="processes: the configurations are spread over J processes, one configuration each at a time "
        "(the same numbers for every J; each process takes some 150 MB; with --save-runs they run here, one "
        "after another) (default: %(default)s)",
    )


def add_backend_argument(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--backend",
        choices=["numpy", "numba"],
        default="numpy",
        help="numba: the compiled closed loop on all cores for the gradient planner with two UAVs and --estimator ekf "
        "(needs pip install 'foxhunt[fast]'; compiled on first use, ~5-10 s, and cached on disk; other "
        "configurations, and --save-runs, run on numpy; "
        "the metrics agree with numpy's to ~1e-12, not bit for bit) (default: %(default)s)",
    )


def backend_missing(backend: str) -> bool:
    """True (and one line on stderr) when --backend numba is asked for without numba."""
    if backend == "numba" and not fastloop.available():
        print("foxhunt: error: --backend numba needs numba: pip install 'foxhunt[fast]'", file=sys.stderr)
        return True
    return False


def with_overrides(sc: Scenario, planner=None, criterion=None, seed=None, estimator=None) -> Scenario:
    """The scenario with the command line's --planner, --criterion, --seed and --estimator."""
    upd: dict = {}
    if planner or criterion:
        upd["planner"] = {k: v for k, v in (("method", planner), ("criterion", criterion)) if v}
    if seed is not None:
        upd["seed"] = seed
    if estimator:
        upd["estimator"] = {"method": estimator}
    return sc.with_overrides(**upd) if upd else sc


def line_list(numbers: list[int], most: int = 10) -> str:
    """'4, 9, 12' of the first `most` line numbers, then ', ...'."""
    return ", ".join(map(str, numbers[:most])) + (", ..." if len(numbers) > most else "")
