"""foxhunt sweep: a grid of Monte Carlo studies over scenario keys, on a Dask cluster (apps.sweep)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from foxhunt.apps import arguments
from foxhunt.apps import sweep as sweeps
from foxhunt.outputs import files

NAME = "sweep"


def add_parser(sub) -> argparse.ArgumentParser:
    w = sub.add_parser(
        NAME,
        help="a grid of Monte Carlo studies over scenario keys, on a Dask cluster (resumable)",
        description="Run every cell of SWEEP.toml's grid (scenario keys x planner x criterion), each a Monte "
        "Carlo of the file's runs, as Dask tasks over chunks of runs: on a new local cluster, or on the "
        "cluster whose scheduler is at --scheduler. Writes DIR/sweep.csv (one row per cell), a figure "
        "final_vs_KEY.png per varied key and DIR/cells/KEY/{metrics.csv,cell.json}; cells already in DIR "
        "are not recomputed. The sweep file format: docs/reference/studies.md. Needs pip install 'foxhunt[cluster]'.",
    )
    w.add_argument("sweep", metavar="SWEEP.toml", help="the sweep file")
    w.add_argument(
        "--out",
        type=Path,
        default=Path("foxhunt-sweep"),
        metavar="DIR",
        help="output folder, and where finished cells are found again (default: %(default)s)",
    )
    w.add_argument(
        "--scheduler",
        metavar="ADDRESS",
        help="address of a running Dask scheduler, e.g. tcp://10.0.0.5:8786 (default: start a local cluster)",
    )
    w.add_argument(
        "--workers",
        type=arguments.positive_int,
        metavar="N",
        help="worker processes of the local cluster, at most one per core (default: one per core; not with "
        "--scheduler); they exit with this process, however it ends",
    )
    w.add_argument(
        "--chunk-size",
        type=arguments.positive_int,
        default=sweeps.DEFAULT_CHUNK,
        metavar="C",
        help="runs per Dask task (default: %(default)s); the results have the same bits for every C",
    )
    w.add_argument("--no-progress", action="store_true", help="no progress bar")
    return w


def run(args) -> int:
    if args.scheduler is not None and args.workers is not None:
        print(
            "foxhunt sweep: error: --workers is for the local cluster; not with --scheduler (see --help)",
            file=sys.stderr,
        )
        return 2
    study = sweeps.load_sweep(args.sweep)  # every error before any output or cluster
    files.check_folder(args.out)
    cores = sweeps.usable_cores()
    workers = args.workers
    if workers is not None and workers > cores:  # each worker is a process of ~125 MB
        print(
            f"foxhunt sweep: warning: --workers {workers} is more than the {cores} cores; using {cores}",
            file=sys.stderr,
        )
        workers = cores
    with files.locked_folder(args.out):  # before the cluster: a second sweep into DIR is refused at once
        if sweeps.unfinished(study, args.out):
            with sweeps.dask_client(args.scheduler, workers) as client:
                done = sweeps.run_sweep(study, args.out, client, args.chunk_size, not args.no_progress)
        else:  # every cell is done: no cluster needed to redraw the table and figures
            done = sweeps.run_sweep(study, args.out, None, args.chunk_size, not args.no_progress)
    print(
        f"{len(study.cells)} cells ({done.computed} computed, {done.reused} already done) x {study.runs} runs "
        f"in {done.seconds:.1f} s -> {args.out}/sweep.csv"
    )
    return 0
