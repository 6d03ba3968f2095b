"""Simulation: the closed loop over Monte Carlo runs, its random streams, metrics and results."""

from foxhunt.sim.simulation import (
    CHUNK_MEMORY,
    MAX_CHUNK,
    Problem,
    SimResult,
    Trajectories,
    concat_trajectories,
    configurations,
    default_chunk_size,
    label,
    montecarlo,
    outlier_delays,
    plan_context,
    plan_step,
    run_chunks,
    run_stream,
    simulate,
    standard_normals,
    summarize,
    toa_noise,
)
