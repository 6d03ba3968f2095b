"""What a simulation returns: per-run trajectories and the metric sums of a batch of runs."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from foxhunt.sim import metrics


@dataclass
class Trajectories:
    """Everything per run and step k = 0..K (row 0: the start and the prior)."""

    positions: np.ndarray  # (M, K+1, N, 2) m
    headings: np.ndarray  # (M, K+1, N) rad
    z: np.ndarray  # (M, K+1, N-1) m, NaN at k = 0
    est: np.ndarray  # (M, K+1, 2) m
    cov: np.ndarray  # (M, K+1, 2, 2) m^2
    criterion: np.ndarray  # (M, K+1), NaN at k = 0
    bound: np.ndarray  # (M, K+1) m, sqrt(trace J_k^-1)
    nis: np.ndarray  # (M, K+1) normalized innovation squared, NaN at k = 0
    infeasible: np.ndarray  # (M, K+1) bool
    rejected: np.ndarray  # (M, K+1) bool, the gate rejected z_k (no update)
    restarted: np.ndarray  # (M, K+1) bool, the estimator restarted from the prior at k (gate lock-out)
    degenerate: np.ndarray  # (M, K+1) bool, the update at k was not finite and was skipped
    impossible: np.ndarray  # (M, K+1) bool, z_k was physically impossible (never used)
    truth: np.ndarray  # (M, K+1, 2) m, the emitter's true position (the same at every k for a static one)
    true_velocity: np.ndarray  # (M, K+1, 2) m/s, a moving emitter's; NaN for a static one
    est_velocity: np.ndarray  # (M, K+1, 2) m/s, a moving emitter's estimated velocity; NaN for a static one

    @classmethod
    def empty(cls, runs: int, steps: int, n_uav: int) -> Trajectories:
        """Arrays for M runs of K steps; the cells a step may leave unset are NaN or False."""
        m, kp1, n = runs, steps + 1, n_uav
        return cls(
            positions=np.empty((m, kp1, n, 2)),
            headings=np.empty((m, kp1, n)),
            z=np.full((m, kp1, n - 1), np.nan),
            est=np.empty((m, kp1, 2)),
            cov=np.empty((m, kp1, 2, 2)),
            criterion=np.full((m, kp1), np.nan),
            bound=np.empty((m, kp1)),
            nis=np.full((m, kp1), np.nan),
            infeasible=np.zeros((m, kp1), dtype=bool),
            rejected=np.zeros((m, kp1), dtype=bool),
            restarted=np.zeros((m, kp1), dtype=bool),
            degenerate=np.zeros((m, kp1), dtype=bool),
            impossible=np.zeros((m, kp1), dtype=bool),
            truth=np.empty((m, kp1, 2)),
            true_velocity=np.full((m, kp1, 2), np.nan),
            est_velocity=np.full((m, kp1, 2), np.nan),
        )

    @property
    def runs(self) -> int:
        return self.positions.shape[0]

    def run(self, i: int) -> Trajectories:
        """Row i alone (still with its run axis, of length 1)."""
        return Trajectories(**{name: getattr(self, name)[i : i + 1] for name in vars(self)})

    @staticmethod
    def concat(parts: list[Trajectories]) -> Trajectories:
        """The runs of several Trajectories, in order."""
        return Trajectories(**{name: np.concatenate([getattr(p, name) for p in parts]) for name in vars(parts[0])})


@dataclass
class SimResult:
    planner: str
    criterion: str
    run_indices: np.ndarray  # (M,)
    sums: metrics.MetricSums
    plan_seconds: float  # wall time in the planner and steering, all steps
    run_seconds: float  # wall time of the whole closed loop
    trajectories: Trajectories | None = field(default=None, repr=False)
    # an unknown emitter height (sim.loop.height_result): its posterior mean, std and bound per run at the end
    height: dict | None = field(default=None, repr=False)

    @property
    def runs(self) -> int:
        return len(self.run_indices)

    def kept_trajectories(self) -> Trajectories:
        """The trajectories; a ValueError when the simulation did not keep them."""
        if self.trajectories is None:
            raise ValueError("trajectories were not kept: simulate(..., keep_trajectories=True)")
        return self.trajectories
