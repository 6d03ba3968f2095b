"""Evaluation metrics (SPEC section 5): RMSE, the bound, ANEES.

Per-run quantities are pure functions over batches; `MetricSums` accumulates
their sums over runs step by step, so chunks of runs can be merged and no
trajectory has to be kept to get the metrics.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from foxhunt import closed_forms
from foxhunt.linalg import quad_inv2, trace, trace_inv2

COLUMNS = ("k", "t", "rmse", "bound", "anees", "mean_sqrt_trace_p", "rejected")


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
        entries = closed_forms.information_2x1(
            info[..., 0, 0],
            info[..., 0, 1],
            info[..., 1, 0],
            info[..., 1, 1],
            r_inv[..., 0, 0],
            h[..., 0, 0],
            h[..., 0, 1],
        )
        out = np.empty(np.broadcast_shapes(info.shape, h.shape[:-2] + (2, 2)))
        out[..., 0, 0], out[..., 0, 1], out[..., 1, 0], out[..., 1, 1] = entries
        return out
    return info + np.swapaxes(h, -1, -2) @ r_inv @ h


def bound_trace(info: np.ndarray) -> np.ndarray:
    """trace J^-1 per run; info (M, 2, 2) -> (M,) [m^2]."""
    return trace_inv2(info)


class ExactSums:
    """Sums of doubles in a (rows, slots) table (e.g. one row per metric, one slot per step k),
    held exactly.

    Floating-point addition is not associative, so a plain sum over runs
    depends on how the runs were split into chunks and in which order the
    chunks were merged. Here every finite double x = q 2^(e-53) (np.frexp,
    q a 53-bit integer) is added as the integer q 2^(e + 1073) in units of
    2^-1126, below the smallest subnormal, so each sum is an exact Python
    integer: any split of the runs, merged in any order, gives the same bits,
    and `values()` rounds each sum once, correctly. Non-finite values (inf,
    NaN) are summed apart as floats and added at the end.
    """

    UNIT_EXPONENT = -1126  # the integers count 2^-1126
    _HALF = 26  # q is split into halves of 27 and 26 bits, so float64 bincounts of them stay exact
    _BINS = 2100  # shifts e + 1073 lie in 0..2097

    def __init__(self, rows: int, slots: int):
        self.exact: list[list[int]] = [[0] * slots for _ in range(rows)]
        self.special = np.zeros((rows, slots))  # sums of the non-finite values

    def add(self, slot: int, values: np.ndarray) -> None:
        """Add values (rows, M) to one slot, row by row; exact for M < 2^26 values per call."""
        values = np.asarray(values, dtype=float)
        rows = len(self.exact)
        if values.shape[0] != rows:
            raise ValueError(f"ExactSums.add: expected {rows} rows, got shape {values.shape}")
        if values.shape[1] >= 1 << self._HALF:
            raise ValueError("ExactSums.add: at most 2^26 values per call")
        finite = np.isfinite(values)
        if not finite.all():
            self.special[:, slot] += np.where(finite, 0.0, values).sum(axis=1)
            values = np.where(finite, values, 0.0)
        mant, exp = np.frexp(values)  # values = mant 2^exp, 0.5 <= |mant| < 1, exp >= -1073
        q = (mant * 2.0**53).astype(np.int64)  # exact: values = q 2^(exp - 53)
        # values = q 2^(shift + UNIT_EXPONENT) with shift = exp + 1073 >= 0; one bin per (row, shift).
        bins = (exp + 1073 + self._BINS * np.arange(rows)[:, None]).ravel()
        # Integer partial sums below 2^53 are exact in float64: |hi| < 2^27, lo < 2^26, M < 2^26.
        hi = np.bincount(bins, weights=(q >> self._HALF).ravel())
        lo = np.bincount(bins, weights=(q & ((1 << self._HALF) - 1)).ravel())
        nz = np.flatnonzero((hi != 0) | (lo != 0))
        for b, h, l in zip(nz.tolist(), hi[nz].tolist(), lo[nz].tolist()):
            row, shift = divmod(b, self._BINS)
            self.exact[row][slot] += ((int(h) << self._HALF) + int(l)) << shift

    def add_binned(self, hi: np.ndarray, lo: np.ndarray, shift0: int) -> None:
        """Add integer sums binned as in `add`, every slot at once: hi, lo (rows, slots, B) int64
        are, for bin j, the sums of q >> _HALF and of q & (2^_HALF - 1) over the values whose
        shift e + 1073 is shift0 + j (values = q 2^(shift + UNIT_EXPONENT); foxhunt.fastloop
        bins its runs' values so). Each must stay below 2^63: at most 2^36 values per bin."""
        r, k, j = np.nonzero((hi != 0) | (lo != 0))
        for row, slot, b, h, l in zip(r.tolist(), k.tolist(), j.tolist(), hi[r, k, j].tolist(), lo[r, k, j].tolist()):
            self.exact[row][slot] += ((h << self._HALF) + l) << (shift0 + b)

    def merge(self, other: ExactSums) -> ExactSums:
        out = ExactSums(0, 0)
        out.exact = [
            [a + b for a, b in zip(ra, rb, strict=True)] for ra, rb in zip(self.exact, other.exact, strict=True)
        ]
        out.special = self.special + other.special
        return out

    def values(self) -> np.ndarray:
        """The sums (rows, slots), each the exact sum correctly rounded to a double (plus non-finite ones)."""
        unit = 1 << -self.UNIT_EXPONENT
        # int / int is correctly rounded in Python, whatever the sizes.
        return np.array([[n / unit for n in row] for row in self.exact]).reshape(self.special.shape) + self.special


@dataclass
class MetricSums:
    """Sums over runs, per step k = 0..K; add chunks with `add`, merge with `merge`.

    The sums are exact (`ExactSums`), so the metrics of runs 0..M-1 have the
    same bits however the runs were chunked or distributed.
    """

    runs: int
    exact: ExactSums  # rows SUM_NAMES, slots k = 0..K
    rejected: np.ndarray  # (K+1,) runs whose z_k the gate rejected (counts: exact in float64)
    infeasible: int = 0  # run-steps flagged infeasible
    restarted: int = 0  # run-steps at which the estimator restarted from the prior (gate lock-out)
    degenerate: int = 0  # run-steps whose update was not finite (skipped)
    impossible: int = 0  # run-steps whose z_k was physically impossible (never used)

    SUM_NAMES = ("sq_error", "bound_tr", "nees", "sqrt_trace_p")

    @classmethod
    def zeros(cls, steps: int, runs: int = 0) -> MetricSums:
        return cls(runs, ExactSums(len(cls.SUM_NAMES), steps + 1), np.zeros(steps + 1))

    def add(self, k: int, est, cov, truth, info) -> None:
        """Add runs' step-k values; est (M, 2), cov (M, 2, 2), truth (M, 2), info (M, 2, 2)."""
        self.exact.add(
            k,
            np.stack(
                [  # rows in SUM_NAMES order
                    squared_error(est, truth),
                    bound_trace(info),
                    nees(est, cov, truth),
                    np.sqrt(trace(cov)),
                ]
            ),
        )

    @classmethod
    def from_values(cls, values: np.ndarray) -> MetricSums:
        """Sums of per-run values (4, K+1, M): the quantities `add` sums (rows in SUM_NAMES
        order: |e_k|^2, trace J_k^-1, NEES_k, sqrt trace P_k of each run), summed as `add` does."""
        out = cls.zeros(values.shape[1] - 1, runs=values.shape[-1])
        for k in range(values.shape[1]):
            out.exact.add(k, values[:, k])
        return out

    def merge(self, other: MetricSums) -> MetricSums:
        return MetricSums(
            self.runs + other.runs,
            self.exact.merge(other.exact),
            self.rejected + other.rejected,
            self.infeasible + other.infeasible,
            self.restarted + other.restarted,
            self.degenerate + other.degenerate,
            self.impossible + other.impossible,
        )

    def sums(self) -> dict[str, np.ndarray]:
        """name in SUM_NAMES -> (K+1,) sums over runs, correctly rounded."""
        return dict(zip(self.SUM_NAMES, self.exact.values()))

    @property
    def sq_error(self) -> np.ndarray:
        """(K+1,) sum of |e|^2 [m^2]."""
        return self.sums()["sq_error"]

    @property
    def bound_tr(self) -> np.ndarray:
        """(K+1,) sum of trace J^-1 [m^2]."""
        return self.sums()["bound_tr"]

    @property
    def nees(self) -> np.ndarray:
        """(K+1,) sum of e^T P^-1 e."""
        return self.sums()["nees"]

    @property
    def sqrt_trace_p(self) -> np.ndarray:
        """(K+1,) sum of sqrt(trace P) [m]."""
        return self.sums()["sqrt_trace_p"]

    def table(self, dt: float) -> dict[str, np.ndarray]:
        """The metrics.csv columns: rmse_k = sqrt(mean |e|^2), bound_k = sqrt(mean trace J^-1),
        anees_k = mean e^T P^-1 e / 2, mean_sqrt_trace_p, rejected_k = fraction of runs gated."""
        m = self.runs
        s = self.sums()
        k = np.arange(len(s["sq_error"]))
        return {
            "k": k,
            "t": np.asarray(k * dt),
            "rmse": np.sqrt(s["sq_error"] / m),
            "bound": np.sqrt(s["bound_tr"] / m),
            "anees": s["nees"] / (2.0 * m),
            "mean_sqrt_trace_p": s["sqrt_trace_p"] / m,
            "rejected": self.rejected / m,  # fraction of runs whose z_k the gate rejected
        }


def anees_interval(runs: int, dim: int = 2, level: float = 0.95) -> tuple[float, float]:
    """Two-sided interval of ANEES for a consistent filter: dim*M*ANEES ~ chi2(dim*M)."""
    from scipy import stats  # ~0.5 s to import: only when a study reports its interval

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
