"""Simulation: a scenario resolved into a `Problem` (`problem`: the world, the estimation set-up,
the planner options, the random draws), the closed loop (`loop`), Monte Carlo studies in
chunks (`montecarlo`), what they return (`results`), the metrics (`metrics`), the headline
figures (`summary`), the workflows of `foxhunt run`, `montecarlo` and `demo` as report objects
(`studies`) and the compiled loop (`fastloop`, optional extra `fast`)."""

from foxhunt.sim.loop import NUMBA_SLICE, PlannedStep, plan_context, plan_step, simulate
from foxhunt.sim.montecarlo import (
    CHUNK_MEMORY,
    MAX_CHUNK,
    MAX_RUN_INDEX,
    MAX_RUNS,
    configurations,
    default_chunk_size,
    label,
    montecarlo,
    run_chunks,
)
from foxhunt.sim.problem import (
    Estimation,
    Problem,
    World,
    outlier_delays,
    run_stream,
    standard_normals,
    toa_noise,
)
from foxhunt.sim.results import SimResult, Trajectories
from foxhunt.sim.summary import RMSE_THRESHOLD, add_efficiency, estimate_summary, run_summary, study_row

__all__ = [
    "CHUNK_MEMORY",
    "MAX_CHUNK",
    "MAX_RUNS",
    "MAX_RUN_INDEX",
    "NUMBA_SLICE",
    "RMSE_THRESHOLD",
    "Estimation",
    "PlannedStep",
    "Problem",
    "SimResult",
    "Trajectories",
    "World",
    "add_efficiency",
    "configurations",
    "default_chunk_size",
    "estimate_summary",
    "label",
    "montecarlo",
    "outlier_delays",
    "plan_context",
    "plan_step",
    "run_chunks",
    "run_stream",
    "run_summary",
    "simulate",
    "standard_normals",
    "study_row",
    "toa_noise",
]
