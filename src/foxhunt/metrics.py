"""Evaluation metrics (SPEC section 5): RMSE, the bound, ANEES.

Per-run quantities are pure functions over batches; `MetricSums` accumulates
their sums over runs step by step, so chunks of runs can be merged and no
trajectory has to be kept to get the metrics.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import stats

from .linalg import inv2, psd_solve, trace

COLUMNS = ("k", "t", "rmse", "bound", "anees", "mean_sqrt_trace_p", "rejected")


def squared_error(est: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """|p_hat - p|^2; est, truth (M, 2) [m] -> (M,) [m^2]."""
    e = est - truth
    return np.sum(e * e, axis=-1)


def nees(est: np.ndarray, cov: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """(p_hat - p)^T P^-1 (p_hat - p); est (M, 2), cov (M, 2, 2), truth (M, 2) -> (M,) [1]."""
    e = (est - truth)[..., None]
    return np.sum(e * psd_solve(cov, e), axis=(-2, -1))


def information_step(info: np.ndarray, h: np.ndarray, r_inv: np.ndarray) -> np.ndarray:
    """J_k = J_{k-1} + H^T R^-1 H; info (M, 2, 2) [1/m^2], h (M, N-1, 2) at the truth, r_inv (N-1, N-1)."""
    return info + np.swapaxes(h, -1, -2) @ r_inv @ h


def bound_trace(info: np.ndarray) -> np.ndarray:
    """trace J^-1 per run; info (M, 2, 2) -> (M,) [m^2]."""
    return trace(inv2(info))


@dataclass
class MetricSums:
    """Sums over runs, per step k = 0..K; add chunks with `add`, merge with `merge`."""

    runs: int
    sq_error: np.ndarray  # (K+1,) sum of |e|^2 [m^2]
    bound_tr: np.ndarray  # (K+1,) sum of trace J^-1 [m^2]
    nees: np.ndarray  # (K+1,) sum of e^T P^-1 e
    sqrt_trace_p: np.ndarray  # (K+1,) sum of sqrt(trace P) [m]
    infeasible: int = 0  # run-steps flagged infeasible
    rejected: np.ndarray | None = None  # (K+1,) runs whose z_k the gate rejected (zeros if None)
    restarted: int = 0  # run-steps at which the estimator restarted from the prior (gate lock-out)

    def __post_init__(self) -> None:
        if self.rejected is None:
            self.rejected = np.zeros_like(self.sq_error)

    @classmethod
    def zeros(cls, steps: int, runs: int = 0) -> "MetricSums":
        z = np.zeros(steps + 1)
        return cls(runs, z.copy(), z.copy(), z.copy(), z.copy())

    def add(self, k: int, est, cov, truth, info) -> None:
        """Add runs' step-k values; est (M, 2), cov (M, 2, 2), truth (M, 2), info (M, 2, 2)."""
        self.sq_error[k] += squared_error(est, truth).sum()
        self.bound_tr[k] += bound_trace(info).sum()
        self.nees[k] += nees(est, cov, truth).sum()
        self.sqrt_trace_p[k] += np.sqrt(trace(cov)).sum()

    def merge(self, other: "MetricSums") -> "MetricSums":
        return MetricSums(
            self.runs + other.runs,
            self.sq_error + other.sq_error,
            self.bound_tr + other.bound_tr,
            self.nees + other.nees,
            self.sqrt_trace_p + other.sqrt_trace_p,
            self.infeasible + other.infeasible,
            self.rejected + other.rejected,
            self.restarted + other.restarted,
        )

    def table(self, dt: float) -> dict[str, np.ndarray]:
        """The metrics.csv columns: rmse_k = sqrt(mean |e|^2), bound_k = sqrt(mean trace J^-1),
        anees_k = mean e^T P^-1 e / 2, mean_sqrt_trace_p, rejected_k = fraction of runs gated."""
        m = self.runs
        k = np.arange(len(self.sq_error))
        return {
            "k": k,
            "t": k * dt,
            "rmse": np.sqrt(self.sq_error / m),
            "bound": np.sqrt(self.bound_tr / m),
            "anees": self.nees / (2.0 * m),
            "mean_sqrt_trace_p": self.sqrt_trace_p / m,
            "rejected": self.rejected / m,  # fraction of runs whose z_k the gate rejected
        }


def anees_interval(runs: int, dim: int = 2, level: float = 0.95) -> tuple[float, float]:
    """Two-sided interval of ANEES for a consistent filter: dim*M*ANEES ~ chi2(dim*M)."""
    dof = dim * runs
    a = (1.0 - level) / 2.0
    return float(stats.chi2.ppf(a, dof) / dof), float(stats.chi2.ppf(1.0 - a, dof) / dof)


def first_time_key(threshold: float) -> str:
    """The summary key of first_time_below for the RMSE, e.g. 'first_time_rmse_below_50m'."""
    return f"first_time_rmse_below_{threshold:g}m"


def first_time_below(values: np.ndarray, t: np.ndarray, threshold: float) -> float | None:
    """First time at which values < threshold, or None if never."""
    idx = np.flatnonzero(values < threshold)
    return float(t[idx[0]]) if idx.size else None
