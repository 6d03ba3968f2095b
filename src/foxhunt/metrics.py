"""Evaluation metrics (SPEC section 5): RMSE, the bound, ANEES.

Per-run quantities are pure functions over batches; `MetricSums` accumulates
their sums over runs step by step, so chunks of runs can be merged and no
trajectory has to be kept to get the metrics.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import stats

from .linalg import quad_inv2, trace, trace_inv2

COLUMNS = ("k", "t", "rmse", "bound", "anees", "mean_sqrt_trace_p")


def squared_error(est: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """|p_hat - p|^2; est, truth (M, 2) [m] -> (M,) [m^2]."""
    e = est - truth
    ex, ey = e[..., 0], e[..., 1]
    return ex * ex + ey * ey


def nees(est: np.ndarray, cov: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """(p_hat - p)^T P^-1 (p_hat - p); est (M, 2), cov (M, 2, 2), truth (M, 2) -> (M,) [1]."""
    return quad_inv2(cov, est - truth)


def information_step(info: np.ndarray, h: np.ndarray, r_inv: np.ndarray) -> np.ndarray:
    """J_k = J_{k-1} + H^T R^-1 H; info (M, 2, 2) [1/m^2], h (M, N-1, 2) at the truth, r_inv (N-1, N-1)."""
    if h.shape[-2] == 1:  # N = 2: J += w h^T h with the scalar w = R^-1, entry by entry
        w = r_inv[..., 0, 0]
        hx, hy = h[..., 0, 0], h[..., 0, 1]
        whx = w * hx
        out = info.copy()
        out[..., 0, 0] += whx * hx
        out[..., 0, 1] += whx * hy
        out[..., 1, 0] += whx * hy
        out[..., 1, 1] += w * hy * hy
        return out
    return info + np.swapaxes(h, -1, -2) @ r_inv @ h


def bound_trace(info: np.ndarray) -> np.ndarray:
    """trace J^-1 per run; info (M, 2, 2) -> (M,) [m^2]."""
    return trace_inv2(info)


@dataclass
class MetricSums:
    """Sums over runs, per step k = 0..K; add chunks with `add`, merge with `merge`."""

    runs: int
    sq_error: np.ndarray  # (K+1,) sum of |e|^2 [m^2]
    bound_tr: np.ndarray  # (K+1,) sum of trace J^-1 [m^2]
    nees: np.ndarray  # (K+1,) sum of e^T P^-1 e
    sqrt_trace_p: np.ndarray  # (K+1,) sum of sqrt(trace P) [m]
    infeasible: int = 0  # run-steps flagged infeasible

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

    @classmethod
    def from_values(cls, values: np.ndarray) -> "MetricSums":
        """Sums of per-run values (4, K+1, M): |e_k|^2, trace J_k^-1, NEES_k, sqrt trace P_k
        of each run (the quantities `add` sums), summed over the runs as `add` does."""
        sq_error, bound_tr, nees_, sqrt_trace_p = (np.sum(v, axis=-1) for v in values)
        return cls(values.shape[-1], sq_error, bound_tr, nees_, sqrt_trace_p)

    def merge(self, other: "MetricSums") -> "MetricSums":
        return MetricSums(
            self.runs + other.runs,
            self.sq_error + other.sq_error,
            self.bound_tr + other.bound_tr,
            self.nees + other.nees,
            self.sqrt_trace_p + other.sqrt_trace_p,
            self.infeasible + other.infeasible,
        )

    def table(self, dt: float) -> dict[str, np.ndarray]:
        """The metrics.csv columns: rmse_k = sqrt(mean |e|^2), bound_k = sqrt(mean trace J^-1),
        anees_k = mean e^T P^-1 e / 2, mean_sqrt_trace_p."""
        m = self.runs
        k = np.arange(len(self.sq_error))
        return {
            "k": k,
            "t": k * dt,
            "rmse": np.sqrt(self.sq_error / m),
            "bound": np.sqrt(self.bound_tr / m),
            "anees": self.nees / (2.0 * m),
            "mean_sqrt_trace_p": self.sqrt_trace_p / m,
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
