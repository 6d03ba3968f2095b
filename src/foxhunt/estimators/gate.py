"""The chi-square gate on the normalized innovation squared, with lock-out recovery."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np

from foxhunt.estimators.base import Estimator, State, Update, put_runs, select, take_runs
from foxhunt.linalg import psd_solve
from foxhunt.models.base import MeasurementModel


def normalized_innovation_squared(nu: np.ndarray, s_cov: np.ndarray) -> np.ndarray:
    """nu^T S^-1 nu per run; nu (M, m), s_cov (M, m, m) -> (M,)."""
    return np.sum(nu * psd_solve(s_cov, nu[..., None])[..., 0], axis=-1)


def finite_runs(est: Estimator, state: State) -> np.ndarray:
    """(M,) bool: the runs whose mean and covariance are finite."""
    mean, cov = est.moments(state)
    return np.all(np.isfinite(mean), axis=-1) & np.all(np.isfinite(cov), axis=(-2, -1))


def gate_threshold(probability: float | None, dim: int) -> float:
    """Chi-square gate on the NIS: reject when NIS > chi2.ppf(probability, dim); None = off (inf)."""
    if probability is None:
        return np.inf
    from scipy import stats  # scipy.stats takes ~0.3 s to import: only when a gate is on

    return float(stats.chi2.ppf(probability, dim))


class GatedUpdate(NamedTuple):
    """One gated update of a batch of runs."""

    state: State  # after the update (a rejected run keeps its predicted state)
    update: Update  # the estimator's update, before the gate (innovation predicted before it)
    nis: np.ndarray  # (M,) normalized innovation squared
    rejected: np.ndarray  # (M,) bool: the gate rejected z_k (no update)
    restarted: np.ndarray  # (M,) bool: the run restarted from the prior and took z_k ungated
    degenerate: np.ndarray  # (M,) bool: the update was not finite (e.g. a singular S); no update
    impossible: np.ndarray  # (M,) bool: z_k is physically impossible (model.impossible); no update, not gated


def gated_update(
    est: Estimator,
    state: State,
    z: np.ndarray,
    s: np.ndarray,
    model: MeasurementModel,
    params,
    threshold: float = np.inf,
) -> GatedUpdate:
    """One update with the chi-square gate: a run whose NIS exceeds `threshold` keeps its
    predicted state (the whole measurement vector is skipped for that run-step). So does a run
    whose update is not finite (degenerate: a singular innovation covariance, an overflow),
    flagged apart from the gate's rejections, so that no NaN ever enters a state.

    Before any of that, a run whose z is physically impossible (`model.impossible`, e.g. a TOA
    1 s off) is taken out: the estimator never sees it (its update runs on the other runs
    only), it keeps its predicted state, its innovation and NIS are NaN, and it is flagged
    `impossible` (neither rejected nor degenerate), with or without a gate (threshold inf)."""
    impossible = np.broadcast_to(np.asarray(model.impossible(z, s), dtype=bool), z.shape[:-1]).copy()
    with np.errstate(all="ignore"):  # a degenerate run is caught below, whatever numpy says of it
        new, upd = _update_possible(est, state, z, s, model, params, impossible)
        nis = normalized_innovation_squared(upd.innovation, upd.innovation_cov)
    degenerate = ~(np.isfinite(nis) & finite_runs(est, new)) & ~impossible
    rejected = (nis > threshold) & ~degenerate & ~impossible
    keep = rejected | degenerate | impossible
    if keep.any():
        new = select(keep, state, new)
    return GatedUpdate(new, upd, nis, rejected, np.zeros_like(rejected), degenerate, impossible)


def _update_possible(
    est: Estimator, state: State, z: np.ndarray, s: np.ndarray, model: MeasurementModel, params, impossible: np.ndarray
) -> tuple[State, Update]:
    """est.update on the runs that are not impossible (M,) only; the others keep `state`, with the
    predicted mean and covariance and a NaN innovation (m,) and innovation covariance (m, m) in
    the Update. With none impossible it is est.update itself (the same bits)."""
    if not impossible.any():
        return est.update(state, z, s, model, params)
    mean, cov = est.moments(state)
    m = z.shape[-1]
    upd = Update(mean, cov, np.full(z.shape, np.nan), np.full(z.shape + (m,), np.nan))
    idx = np.flatnonzero(~impossible)
    if idx.size == 0:
        return state, upd
    sub, sub_upd = est.update(take_runs(state, idx), z[idx], s[idx], model.runs(idx), params)
    merged = []
    for a, b in zip(upd, sub_upd):
        a = np.array(a, dtype=float)  # a copy: the predicted moments are the state's own arrays
        a[idx] = b
        merged.append(a)
    return put_runs(state, idx, sub), Update(*merged)


@dataclass
class Gate:
    """The chi-square gate of one batch of runs, with lock-out recovery.

    A run whose NIS exceeds the threshold skips the update (keeps its predicted state). An
    estimator that took in an outlier in the first steps, while the prior is too wide for
    any gate to tell it apart, can end up sure of a wrong place and reject every later
    measurement; so after `patience` consecutive rejections (0 = never) the run's estimator
    restarts from the prior and takes in the current measurement ungated. A physically
    impossible measurement (gated_update) is neither a rejection nor an acceptance: it leaves
    the run's streak as it was.
    """

    probability: float | None  # chi-square probability of the gate; None = off
    patience: int
    prior_mean: np.ndarray  # (2,) [m]
    prior_cov: np.ndarray  # (2, 2) [m^2]
    streak: np.ndarray  # (M,) consecutive rejections so far
    _thresholds: dict = field(default_factory=dict, repr=False)  # measurement size -> threshold

    @classmethod
    def make(cls, probability: float | None, patience: int, prior_mean, prior_cov, runs: int) -> Gate:
        return cls(probability, patience, prior_mean, prior_cov, np.zeros(runs, dtype=int))

    def threshold(self, dim: int) -> float:
        """gate_threshold for dim measurements (flight data may have fewer than N - 1)."""
        if dim not in self._thresholds:
            self._thresholds[dim] = gate_threshold(self.probability, dim)
        return self._thresholds[dim]

    def update(
        self, est: Estimator, state: State, z: np.ndarray, s: np.ndarray, model: MeasurementModel, params
    ) -> GatedUpdate:
        """gated_update with the restart after `patience` rejections in a row."""
        res = gated_update(est, state, z, s, model, params, self.threshold(z.shape[-1]))
        new, rejected, restarted = res.state, res.rejected, res.restarted
        # An impossible z is the data's fault, not the estimator's: it leaves the streak as it was.
        self.streak = np.where(rejected, self.streak + 1, np.where(res.impossible, self.streak, 0))
        if self.patience > 0 and np.any(self.streak >= self.patience):
            idx = np.flatnonzero(self.streak >= self.patience)
            fresh = est.reset(take_runs(state, idx), slice(None), self.prior_mean, self.prior_cov, params)
            with np.errstate(all="ignore"):
                sub, _ = est.update(fresh, z[idx], s[idx], model.runs(idx), params)
            bad = ~finite_runs(est, sub)  # restarted, but the update degenerated: keep the prior
            if bad.any():
                sub = select(bad, fresh, sub)
                res.degenerate[idx[bad]] = True
            new = put_runs(new, idx, sub)
            rejected[idx], restarted[idx], self.streak[idx] = False, True, 0
        return res._replace(state=new)
