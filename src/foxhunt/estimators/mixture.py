"""A Gaussian-sum filter that splits where the measurement is nonlinear (`[estimator] method = "gsf"`).

From a wide prior the range-difference likelihood is a band a few metres wide and kilometres
long, curved across the prior, and the posterior has several modes where the first bands
cross; one Gaussian linearized at the prior mean cannot follow it (the EKF's error). Here the
posterior is a sum of Gaussians, each small enough that the measurement is linear across it:

0. **Start** from the prior as a grid of Gaussians `grid` prior standard deviations apart
   (`prior_split`), so that every part of the prior is near a component however the first
   bands curve.
1. **Split.** Before an update, the nonlinearity of h across component i along an axis w is
   measured with the three-point Gauss-Hermite rule,
     eta_i = (1/6) sum_{t = +-sqrt 3} d(t)^T R^-1 d(t),   d(t) = h(m_i + t w) - h(m_i) - t H_i w,
   which for a quadratic h is E[d^T R^-1 d] over the component exactly (`nonlinearity`), on
   both principal axes of the information; w is the least-informed one for one range
   difference (along the band: across it the update copes with the curvature), the more
   nonlinear one for two or more (three UAVs: a wide component is nonlinear across both, and
   splitting along one only left the truth's component 45 m off after the first update of a
   3-UAV locate from a 20 km prior, with a weight of 1e-4; `_split_axis`). A
   component with eta_i > `split`, within reach of the band (its NIS under the unscented S
   at most `reach`) and not negligible (its predicted weight within `prune` of the run's
   heaviest) is split along w into children small enough (`split_offsets`: eta scales with
   the fourth power of the size; DeMars, Bishop & Jah's three components for the smallest
   split), and the test repeats on the children (up to `max_splits` rounds per update).
2. **Update.** Every component by the EKF (`kalman.ekf_update`), its weight by its
   innovation likelihood: w_i <- w_i N(nu_i; 0, S_i), normalized per run.
3. **Prune** the components lighter than `prune` (the heaviest one always stays). 1e-3 is as
   accurate as 1e-5 in the studies (docs/estimators.md) and in the 3-UAV round trips of
   tests/test_ingest.py, and costs 2x the EKF in the closed loop at M = 10 000 against 6x.
4. **Collapse.** When h is linear across the whole mixture (the components' h(m_i) deviate
   from the linearization at the mixture mean m by sum_i w_i d_i^T R^-1 d_i < `merge`) and so
   is its Jacobian (relative variation below `turn`: the information on where along the band
   the emitter is comes from the Jacobian turning, step after step), the run's mixture is
   replaced by its moment-matched Gaussian. The test is made at the start of the next update,
   with that update's UAV positions, on the linearizations at the components that steps 1 and
   2 use too (the moments, all that planners and outputs see, are the same either way). From
   then on it is the EKF, on a covariance small enough for it, tested every `recheck` updates
   and split again only if the geometry makes the measurement nonlinear across it (a UAV
   passing close to the emitter).

A state larger than the position (a moving emitter's velocity; the UAVs' GNSS biases,
estimators.gnss_bias) is carried whole by every component: the prior's grid and the splits are
along the position only, the rest of a component moving with it by its regression on the position
(`joint_split`, `_children`), and the split and collapse tests see the position's marginal with the
2-D model (`position_model`); the update is the EKF's on the whole state.

Planners, the gate and the outputs see the mixture's mean and covariance. Storage: the
components of run m are padded to the largest count among the runs, (M, C, ...); an empty
slot has log-weight -inf. The update works on the flat list of live components, so its cost
follows their number: tens per run in the first steps (`prune` bounds them: with 1e-3, about 40
per run after the first update of the default scenario, 30 to 8 over the next six), one per run soon
after.

Cost (`gsf_update`). A run of one Gaussian that is not split (between rechecks, or rechecked
and linear) is updated by `ekf_update` directly, whatever the rest of the batch holds: the
mixture code, which would give the same bits, sees only the runs that hold a mixture or split
now, in slices of about SLICE components (its working memory does not grow with the batch). The
first update is the dearest (the prior's grid split into about 260 components per run before
the prune). In a batch every run starts from the same grid with the UAVs at the same place, so
only the NIS and the weights differ between runs: those runs go through `split_shared` and
`update_shared`, which test each component and compute its gain once for all of them and give
the same bits as `split` and `update_components` run by run. For one range difference the split
test, the collapse test and the moments are written entry by entry (numpy's matmuls on stacks
of 2x2 matrices cost several times more). At M = 10 000 (gradient/D, default scenario) the
closed loop costs about 2x the EKF's per run-step (`benchmarks/bench_gsf_cost.py`), most of the
difference in the first eight updates.
"""

from __future__ import annotations

from typing import Annotated, NamedTuple

import numpy as np
from pydantic import Field

from foxhunt.estimators.base import EstimatorParams, Update, put_runs, register_estimator, take_runs
from foxhunt.estimators.gate import normalized_innovation_squared
from foxhunt.estimators.kalman import ekf_correct, ekf_gain, ekf_update, ekf_update_linearized
from foxhunt.linalg import cholesky2, psd_solve, sym2, symmetrize
from foxhunt.models.base import Linearization, MeasurementModel
from foxhunt.models.transition import TransitionModel, position, position_cov, predict_gaussian


class GsfParams(EstimatorParams):
    """`[estimator]` keys of the Gaussian-sum filter."""

    grid: Annotated[float, Field(gt=0, le=1)] = 1.0  # spacing of the prior's grid, in prior standard deviations
    """The prior starts as a grid of Gaussians this many prior stds apart."""
    split: Annotated[float, Field(gt=0)] = 2.5  # split a component when its nonlinearity eta exceeds this (units of R)
    """Split a component whose nonlinearity along the band exceeds this (units of R)."""
    merge: Annotated[float, Field(gt=0)] = 0.05  # collapse a run's mixture when h is this linear across it
    """Collapse a run to one Gaussian when h deviates from linear across it by less."""
    turn: Annotated[float, Field(gt=0)] = 0.01  # ... and its Jacobian varies by less than this across it
    """... and its Jacobian varies by less than this across it."""
    reach: Annotated[float, Field(gt=0)] = 50.0  # split only components whose NIS is at most this
    """Split only components whose NIS is at most this."""
    prune: Annotated[float, Field(ge=0, lt=1e-2)] = (
        1e-3  # drop components lighter than this (docs/estimators.md: 1e-5..1e-3 as accurate)
    )
    """Drop components lighter than this."""
    recheck: Annotated[int, Field(ge=1, le=1000)] = 5  # check a one-Gaussian run's nonlinearity every this many updates
    """Test a one-Gaussian run for nonlinearity every this many updates."""
    max_splits: Annotated[int, Field(ge=0, le=40)] = 16  # split rounds per update at most
    """Split rounds per update at most."""
    max_components: Annotated[int, Field(ge=1, le=100_000)] = 2000  # per run; no split beyond
    """Components per run at most."""


# DeMars, Bishop & Jah (2013), the three-component split of N(0, 1)
SPLIT_WEIGHTS = np.array([0.2252246249, 0.5495507502, 0.2252246249])
SPLIT_MEANS = np.array([-1.0575154615, 0.0, 1.0575154615])
SPLIT_STD = 0.6715662887
GRID_EXTENT = 3.5  # the prior's grid covers it out to this many standard deviations
SPLIT_REACH = 3.0  # a split covers the component out to this many standard deviations
SLICE = 2**16  # components per slice of runs in an update (its working memory, ~1 KB each, whatever the batch)
_GH = np.sqrt(3.0)  # the three-point Gauss-Hermite nodes are 0, +-sqrt 3 with weights 2/3, 1/6, 1/6


class MixtureState(NamedTuple):
    """State of the Gaussian-sum filter; mean and cov are the mixture's moments."""

    mean: np.ndarray  # (M, n) [m], position first (n = 2; with the GNSS biases 2 + 2N, estimators.gnss_bias)
    cov: np.ndarray  # (M, n, n) [m^2]
    means: np.ndarray  # (M, C, n) [m] component means
    covs: np.ndarray  # (M, C, n, n) [m^2] component covariances
    log_weights: np.ndarray  # (M, C) normalized per run; -inf = empty slot
    updates: np.ndarray  # (M,) int: updates since the start or the last reset

    def align(self, other: MixtureState) -> tuple[MixtureState, MixtureState]:
        """Both states padded to the same number of slots (for select and put_runs)."""
        c = max(self.log_weights.shape[1], other.log_weights.shape[1])
        return _grow(self, c), _grow(other, c)


class Flat(NamedTuple):
    """The live components of a batch, run by run: component t belongs to run rows[t]."""

    rows: np.ndarray  # (T,) int, non-decreasing (a whole batch's: every run at least once)
    means: np.ndarray  # (T, n) [m]
    covs: np.ndarray  # (T, n, n) [m^2]
    log_weights: np.ndarray  # (T,)


def flatten(state: MixtureState) -> Flat:
    rows, cols = np.nonzero(np.isfinite(state.log_weights))
    return Flat(rows, state.means[rows, cols], state.covs[rows, cols], state.log_weights[rows, cols])


def _starts(rows: np.ndarray) -> np.ndarray:
    """Index of each run's first component in a flat list (rows non-decreasing)."""
    return np.flatnonzero(np.r_[True, rows[1:] != rows[:-1]])


def _run_of(rows: np.ndarray) -> np.ndarray:
    """Each component's run as an index into the runs present, in order (rows non-decreasing)."""
    return np.cumsum(np.r_[0, rows[1:] != rows[:-1]])


def run_sum(x: np.ndarray, rows: np.ndarray) -> np.ndarray:
    """Per-run sums of x (T, ...) over its components -> (runs present, ...)."""
    return np.add.reduceat(x, _starts(rows), axis=0)


def run_log_normalize(log_w: np.ndarray, rows: np.ndarray) -> np.ndarray:
    """Log-weights (T,) shifted so that each run's weights sum to 1."""
    st, run = _starts(rows), _run_of(rows)
    top = np.maximum.reduceat(log_w, st)
    return log_w - (top + np.log(np.add.reduceat(np.exp(log_w - top[run]), st)))[run]


def flat_moments(f: Flat) -> tuple[np.ndarray, np.ndarray]:
    """Mixture mean (M, n) and covariance (M, n, n): sum w (P_i + (m_i - m)(m_i - m)^T), entry by entry for n = 2."""
    w = np.exp(f.log_weights)
    mean = run_sum(w[:, None] * f.means, f.rows)
    d = f.means - mean[_run_of(f.rows)]
    if f.means.shape[-1] != 2:
        return mean, symmetrize(run_sum(w[:, None, None] * (f.covs + d[:, :, None] * d[:, None, :]), f.rows))
    c = np.stack(
        [f.covs[:, 0, 0] + d[:, 0] * d[:, 0], f.covs[:, 0, 1] + d[:, 0] * d[:, 1], f.covs[:, 1, 1] + d[:, 1] * d[:, 1]],
        axis=-1,
    )
    c = run_sum(w[:, None] * c, f.rows)
    return mean, sym2(c[:, 0], c[:, 1], c[:, 2])


def pack(parts: list[Flat], runs: int, updates: np.ndarray) -> MixtureState:
    """The padded state of flat lists of components of disjoint sets of runs (each list's rows
    non-decreasing; together every run at least once), moments included: each list is written to
    its runs' slots as it is (no concatenation and sort: a run's components are in one list)."""
    count = np.zeros(runs, dtype=int)
    for f in parts:
        count += np.bincount(f.rows, minlength=runs)
    c = int(count.max(initial=1))
    n = parts[0].means.shape[-1]
    means, covs = np.zeros((runs, c, n)), np.broadcast_to(np.eye(n), (runs, c, n, n)).copy()
    log_w = np.full((runs, c), -np.inf)
    mean, cov = np.empty((runs, n)), np.empty((runs, n, n))
    for f in parts:
        st = _starts(f.rows)
        slot = np.arange(len(f.rows)) - np.repeat(st, np.diff(np.r_[st, len(f.rows)]))
        means[f.rows, slot], covs[f.rows, slot], log_w[f.rows, slot] = f.means, f.covs, f.log_weights
        mean[f.rows[st]], cov[f.rows[st]] = flat_moments(f)
    return MixtureState(mean, cov, means, covs, log_w, updates)


def _grow(state: MixtureState, c: int) -> MixtureState:
    """The state with at least c slots per run (new slots empty)."""
    extra = c - state.log_weights.shape[1]
    if extra <= 0:
        return state
    m, n = state.mean.shape
    return state._replace(
        means=np.concatenate([state.means, np.zeros((m, extra, n))], axis=1),
        covs=np.concatenate([state.covs, np.broadcast_to(np.eye(n), (m, extra, n, n))], axis=1),
        log_weights=np.concatenate([state.log_weights, np.full((m, extra), -np.inf)], axis=1),
    )


def prior_split(prior_mean, prior_cov, spacing: float, extent: float = GRID_EXTENT) -> Flat:
    """The prior as a grid of Gaussians (one run): N(m_0, P_0) ~ sum_i w_i N(m_0 + L u_i, beta^2 P_0),
    u_i on a square grid of spacing beta = `spacing` within |u_i| <= extent, w_i ~ N(u_i; 0, (1 - beta^2) I)
    (N(0, I) is the mixture of N(u, beta^2 I) over u ~ N(0, (1 - beta^2) I)), L L^T = P_0. So that
    every part of the prior is near some component whatever the first bands look like (one
    component split along the first band only would follow its tangent, not its curve)."""
    g = spacing * np.arange(-np.floor(extent / spacing), np.floor(extent / spacing) + 1)
    u = np.stack(np.meshgrid(g, g, indexing="ij"), axis=-1).reshape(-1, 2)
    u = u[np.sum(u * u, axis=-1) <= extent * extent]
    beta2 = min(spacing * spacing, 0.5)
    means = np.asarray(prior_mean, float) + u @ np.linalg.cholesky(prior_cov).T
    covs = np.broadcast_to(beta2 * np.asarray(prior_cov, float), (len(u), 2, 2)).copy()
    lw = -0.5 * np.sum(u * u, axis=-1) / (1.0 - beta2)
    return Flat(np.zeros(len(u), dtype=int), means, covs, lw - np.log(np.sum(np.exp(lw))))


def _prior_state(prior_mean, prior_cov, runs: int, params: GsfParams) -> MixtureState:
    """The prior's grid in every run; a prior over more than the position (n > 2) is split along the
    position only (`joint_split`: each component the prior's conditional given its position part)."""
    prior_mean, prior_cov = np.asarray(prior_mean, float), np.asarray(prior_cov, float)
    g = prior_split(position(prior_mean), position_cov(prior_cov), params.grid)
    if len(prior_mean) != 2:
        g = g._replace(means=joint_split(prior_mean, prior_cov, g.means))
        beta2 = min(params.grid**2, 0.5)  # prior_split's
        g = g._replace(covs=np.broadcast_to(joint_cov(prior_cov, beta2), (len(g.rows),) + prior_cov.shape))
    c, n = len(g.rows), len(prior_mean)
    return MixtureState(
        np.broadcast_to(prior_mean, (runs, n)).copy(),
        np.broadcast_to(prior_cov, (runs, n, n)).copy(),
        np.broadcast_to(g.means, (runs, c, n)).copy(),
        np.broadcast_to(g.covs, (runs, c, n, n)).copy(),
        np.broadcast_to(g.log_weights, (runs, c)).copy(),
        np.zeros(runs, dtype=int),
    )


def _regression(cov: np.ndarray) -> np.ndarray:
    """P[:, :2] P_pp^-1 (..., n, 2): the state's change per unit change of its position (its regression on the
    position), cov (..., n, n)."""
    return np.swapaxes(psd_solve(position_cov(cov), cov[..., :2, :]), -1, -2)


def joint_split(mean: np.ndarray, cov: np.ndarray, positions: np.ndarray) -> np.ndarray:
    """The means (T, n) of the parts of N(mean (n,), cov (n, n)) whose position parts are `positions` (T, 2) (a
    split along the position): mean + W (p_i - mean_p) with W = P[:, :2] P_pp^-1, the position part exact."""
    out = mean + (positions - mean[:2]) @ _regression(cov).T
    out[:, :2] = positions
    return out


def joint_cov(cov: np.ndarray, beta2: float) -> np.ndarray:
    """The covariance of a part of a split whose position block is beta2 P_pp: P - (1 - beta2) W P_pp W^T
    (the conditional's covariance given the position, plus beta2 of the position's)."""
    w = _regression(cov)
    out = symmetrize(cov - (1.0 - beta2) * (w @ position_cov(cov) @ np.swapaxes(w, -1, -2)))
    out[..., :2, :2] = beta2 * position_cov(cov)
    return out


def gsf_init(prior_mean, prior_cov, run_indices, seed, params: GsfParams) -> MixtureState:
    """The prior's grid (prior_split) in every run; the mean and covariance are the prior's."""
    return _prior_state(prior_mean, prior_cov, len(run_indices), params)


def gsf_reset(state: MixtureState, idx, prior_mean, prior_cov, params: GsfParams) -> MixtureState:
    """Runs idx restart from the prior's grid (the slots grow to hold it)."""
    sel = np.arange(len(state.mean))[idx]
    fresh = _prior_state(prior_mean, prior_cov, len(sel), params)
    return put_runs(state, sel, fresh)


def gsf_predict(state: MixtureState, transition: TransitionModel, dt: float, params) -> MixtureState:
    """Every component's Kalman prediction over dt [s] (P_i += Q(dt) for the static emitter), and the
    mixture's moments' (a linear transition moves them so)."""
    means, covs = predict_gaussian(state.means, state.covs, transition, dt)
    if covs is state.covs and means is state.means:
        return state
    mean, cov = predict_gaussian(state.mean, state.cov, transition, dt)
    return state._replace(mean=mean, cov=cov, means=means, covs=covs)


def _logdet(a: np.ndarray) -> np.ndarray:
    """log det of symmetric positive definite (..., m, m); a plain log for m = 1."""
    if a.shape[-1] == 1:
        return np.log(a[..., 0, 0])
    return np.linalg.slogdet(a)[1]


def _quad(d: np.ndarray, r: np.ndarray) -> np.ndarray:
    """d^T R^-1 d over the last axis; d (..., m), r (m, m) or (..., m, m) broadcast to d."""
    return normalized_innovation_squared(d, np.broadcast_to(r, d.shape[:-1] + r.shape[-2:]))


# ------------------------------------------------------------------ linearizations of components


def _lin_take(lin: Linearization, idx) -> Linearization:
    """The linearizations idx of a stack (T, ...); R passes through where it is one (m, m) for all."""
    noise = lin.noise if lin.noise.ndim == 2 else lin.noise[idx]
    return Linearization(lin.h[idx], lin.jac[idx], noise, None)


def _lin_concat(parts: list[Linearization]) -> Linearization:
    """Stacks of linearizations one after the other."""
    if all(p.noise.ndim == 2 for p in parts):
        noise = parts[0].noise  # a model's constant R
    else:
        noise = np.concatenate([np.broadcast_to(p.noise, p.h.shape[:-1] + p.noise.shape[-2:]) for p in parts])
    return Linearization(np.concatenate([p.h for p in parts]), np.concatenate([p.jac for p in parts]), noise, None)


def _linearize(means: np.ndarray, rows: np.ndarray, s: np.ndarray, model: MeasurementModel) -> Linearization:
    """h, H and R at component means (T, 2) of runs rows (T,), the UAVs at s (M, N, 2)."""
    lin = model.runs(rows).linearize(means, s[rows])
    return Linearization(lin.h, lin.jac, lin.noise, None)


# ------------------------------------------------------------------ step 1: the split


class Shape(NamedTuple):
    """What the split test needs of T components and does not take from z (`shape`)."""

    eta: np.ndarray  # (T, 2) nonlinearity along the axes (module doc, step 1), in units of R
    axes: np.ndarray  # (T, 2, 2) [m] the axes L v_0 (least informed), L v_1 as columns, one std long
    h_mean: np.ndarray  # (T, m) [m] E[h] over the component (five points)
    s_ut: np.ndarray  # (T, m, m) [m^2] cov[h] + R over the component
    logdet: np.ndarray  # (T,) log det s_ut


def shape(means, covs, lin: Linearization, s, model: MeasurementModel) -> Shape:
    """How nonlinear h is across each of T components along its principal axes in the
    information's metric (the least-informed first), and the moments of h over it.

    With P = L L^T and the whitened information A = (H L)^T R^-1 (H L), the axis is
    w = L v for the unit eigenvector v of A's smallest eigenvalue (for one range difference:
    along the band, where H w = 0); eta = (1/6) sum_{t = +-sqrt 3} d(t)^T R^-1 d(t) with
    d(t) = h(m + t w) - h(m) - t H w. The five points m, m +- sqrt 3 L v_j give the moments
    of h over the component (weights 1/3 and 1/6): h_mean and s_ut = cov + R.
    means (T, 2), covs (T, 2, 2), lin the linearization at the means, s (T, N, 2)."""
    if lin.h.shape[-1] == 1:
        return _shape_one(means, covs, lin, s, model)
    chol = cholesky2(covs)
    rb = np.broadcast_to(lin.noise, lin.h.shape[:-1] + lin.noise.shape[-2:])
    hl = lin.jac @ chol  # (T, m, 2)
    _, v = np.linalg.eigh(symmetrize(np.swapaxes(hl, -1, -2) @ psd_solve(rb, hl)))
    steps = _GH * (chol @ v)  # (T, 2, 2): column j = sqrt 3 L v_j
    pts = means[:, None, :] + np.concatenate([steps, -steps], axis=-1).swapaxes(-1, -2)  # (T, 4, 2)
    hp = model.predict(pts, s[:, None])  # (T, 4, m)
    lin_step = np.swapaxes(lin.jac @ steps, -1, -2)  # (T, 2, m): H sqrt 3 L v_j
    lin_pts = lin.h[:, None, :] + np.concatenate([lin_step, -lin_step], axis=1)
    q = _quad(model.residual(hp, lin_pts), rb[:, None])
    eta = (q[:, :2] + q[:, 2:]) / 6.0  # (T, 2): along v_0 (least informed) and v_1
    h_mean = lin.h / 3.0 + hp.sum(axis=1) / 6.0
    dev = np.concatenate([lin.h[:, None], hp], axis=1) - h_mean[:, None]
    wc = np.r_[1.0 / 3.0, np.full(4, 1.0 / 6.0)]
    s_ut = np.einsum("j,tja,tjb->tab", wc, dev, dev) + rb
    return Shape(eta, steps / _GH, h_mean, s_ut, _logdet(s_ut))


def _shape_one(means, covs, lin: Linearization, s, model: MeasurementModel) -> Shape:
    """shape for one measurement (m = 1, two UAVs), entry by entry (numpy's small matmuls and
    temporaries cost several times more; this is the test made on every component of every
    mixture at every update). With L = [[l00, 0], [l10, l11]] and g = H L, A = g g^T / r: v_1 =
    g / |g| and v_0 is v_1 turned by 90 degrees (v = 0 where g = 0, and eta 0)."""
    mx, my = means[:, 0], means[:, 1]
    h, hx, hy = lin.h[:, 0], lin.jac[:, 0, 0], lin.jac[:, 0, 1]
    r = lin.noise[..., 0, 0]
    l00 = np.sqrt(covs[:, 0, 0])
    l10 = covs[:, 0, 1] / l00
    l11 = np.sqrt(np.maximum(covs[:, 1, 1] - l10 * l10, 0.0))
    g0, g1 = hx * l00 + hy * l10, hy * l11
    n = np.sqrt(g0 * g0 + g1 * g1)
    n = n + (n == 0.0)
    c0, c1 = g0 / n, g1 / n
    axes = np.empty((len(mx), 2, 2))  # columns L v_0, L v_1
    axes[:, 0, 0], axes[:, 1, 0] = l00 * -c1, l10 * -c1 + l11 * c0
    axes[:, 0, 1], axes[:, 1, 1] = l00 * c0, l10 * c0 + l11 * c1
    sx, sy = _GH * axes[:, 0, :].T, _GH * axes[:, 1, :].T  # (2, T): sqrt 3 L v_j
    pts = np.empty((4, len(mx), 2))  # m + sqrt 3 L v_0, m + sqrt 3 L v_1, then minus
    pts[:2, :, 0], pts[:2, :, 1] = mx + sx, my + sy
    pts[2:, :, 0], pts[2:, :, 1] = mx - sx, my - sy
    hp = model.predict(pts, s)[..., 0]  # (4, T)
    lin_step = hx * sx + hy * sy  # (2, T): H sqrt 3 L v_j
    ep, em = hp[:2] - (h + lin_step), hp[2:] - (h - lin_step)
    eta = ((ep * (ep / r) + em * (em / r)) / 6.0).T  # (T, 2)
    h_mean = h / 3.0 + (((hp[0] + hp[1]) + hp[2]) + hp[3]) / 6.0
    e, ek = h - h_mean, hp - h_mean
    s_ut = (e * e / 3.0 + (((ek[0] * ek[0] + ek[1] * ek[1]) + ek[2] * ek[2]) + ek[3] * ek[3]) / 6.0) + r
    return Shape(eta, axes, h_mean[:, None], s_ut[:, None, None], np.log(s_ut))


def reach_nis(sh: Shape, z: np.ndarray, model: MeasurementModel) -> tuple[np.ndarray, np.ndarray]:
    """The NIS of z (..., m) under each component's unscented innovation covariance (sh broadcast
    to z), and the component's predicted log-likelihood -(nis + log det S_ut) / 2; -> (...,) twice."""
    nis = _quad(model.residual(z, sh.h_mean), sh.s_ut)
    return nis, -0.5 * (nis + sh.logdet)


def nonlinearity(means, covs, z, s, model: MeasurementModel):
    """`shape` and `reach_nis` of T components: means (T, 2), covs (T, 2, 2), z (T, m), s (T, N, 2)
    -> eta (T, 2) along w = L v_0 and L v_1, those axes (T, 2, 2) [m] (columns, one standard
    deviation long), nis (T,), loglik (T,)."""
    sh = shape(means, covs, model.linearize(means, s), s, model)
    nis, loglik = reach_nis(sh, z, model)
    return sh.eta, sh.axes, nis, loglik


def split_offsets(
    eta: float | np.ndarray, threshold: float, reach: float = SPLIT_REACH
) -> tuple[np.ndarray, np.ndarray, float]:
    """The 1-D split of N(0, 1) that makes a component with nonlinearity eta linear enough.

    eta scales with the fourth power of the component's size, so the children need the
    standard deviation beta = (threshold / eta)^(1/4) (at most SPLIT_STD); they sit on a grid of
    spacing 2 beta over [-reach, reach] (at most 1) with weights N(u; 0, 1 - beta^2), the
    discretized identity N(0, 1) = int N(u, beta^2) N(u; 0, 1 - beta^2) du. For the smallest
    split (beta = SPLIT_STD) it is DeMars' three components.
    Returns offsets (n,) and log-weights (n,) in standard deviations, and beta."""
    beta = float(min(SPLIT_STD, (threshold / float(eta)) ** 0.25))
    if beta >= SPLIT_STD:
        return SPLIT_MEANS, np.log(SPLIT_WEIGHTS), SPLIT_STD
    step = min(2.0 * beta, 1.0)
    k = int(np.floor(reach / step))
    u = step * np.arange(-k, k + 1)
    lw = -0.5 * u * u / (1.0 - beta * beta)
    return u, lw - np.log(np.sum(np.exp(lw))), beta


def _split_axis(sh: Shape) -> tuple[np.ndarray, np.ndarray]:
    """The nonlinearity (T,) and axis (T, 2) [m] a component is split along: for one range
    difference (m = 1) the least-informed axis (along the band; across it the update copes with
    the curvature), else the more nonlinear of the two principal axes (with two range
    differences or more, both are informed and a wide component is nonlinear across both)."""
    if sh.h_mean.shape[-1] == 1:
        return sh.eta[:, 0], sh.axes[:, :, 0]
    j = np.argmax(sh.eta, axis=1)
    t = np.arange(len(j))
    return sh.eta[t, j], sh.axes[t, :, j]


def _to_split(eta, nis, pred, best, params: GsfParams) -> np.ndarray:
    """Which tested components to split (module doc, step 1): nonlinear along the band (axis 0;
    across it the update copes with the curvature), within reach, and not negligible against the
    heaviest predicted weight `best` of their run (pred and best: log-weights after the update)."""
    return (eta > params.split) & (nis <= params.reach) & (pred >= best + np.log(max(params.prune, 1e-300)))


def _children(means, covs, log_w, eta, axis, params: GsfParams):
    """The children of n components (means (n, d), covs (n, d, d), log_w (n,)) split along axis
    (n, 2) [m] (one std long, in the position), sized by their eta (n,) (split_offsets, rounded to a
    few sizes so that they batch). -> parent (k,) (index into the n), means (k, d), covs (k, d, d),
    log-weights (k,), ordered by size, then parent, then child. A state larger than the position
    (d > 2) is split along W w (`_regression`): the rest of the state moves with the position."""
    level = np.ceil(np.log(eta / params.split) / np.log(1.0 / SPLIT_STD**4) * 2.0) / 2.0
    level = np.minimum(level, 12.0)
    parent, c_means, c_covs, c_lw = [], [], [], []
    for lev in np.unique(level):
        at = np.flatnonzero(level == lev)
        u, lw, beta = split_offsets(SPLIT_STD ** (-4.0 * lev) * params.split, params.split)
        w = axis[at]
        if means.shape[-1] != 2:
            w = (_regression(covs[at]) @ w[..., None])[..., 0]
        n = len(u)
        parent.append(np.repeat(at, n))
        c_means.append((means[at, None, :] + u[None, :, None] * w[:, None, :]).reshape(-1, means.shape[-1]))
        c = symmetrize(covs[at] - (1.0 - beta * beta) * (w[:, :, None] * w[:, None, :]))
        c_covs.append(np.repeat(c, n, axis=0))
        c_lw.append((log_w[at, None] + lw[None, :]).reshape(-1))
    return np.concatenate(parent), np.concatenate(c_means), np.concatenate(c_covs), np.concatenate(c_lw)


def split(f: Flat, lin: Linearization, z, s, model: MeasurementModel, params: GsfParams, check: np.ndarray):
    """Split the nonlinear components that matter (module doc, step 1) in the runs where check
    (M,) bool: each round tests the components not tested yet (at first all of those runs',
    then the children of the last round); a run holding more than max_components is split no
    further. lin is the linearization at f's means; -> the new (Flat, Linearization)."""
    runs = len(check)
    fresh = check[f.rows]
    best = np.full(runs, -np.inf)  # per run: the heaviest predicted weight seen
    for _ in range(params.max_splits):
        cand = np.flatnonzero(fresh)
        if cand.size == 0:
            break
        rc = f.rows[cand]
        sh = shape(position(f.means[cand]), position_cov(f.covs[cand]), _lin_take(lin, cand), s[rc], model.runs(rc))
        nis, loglik = reach_nis(sh, z[rc], model.runs(rc))
        pred = f.log_weights[cand] + loglik
        np.maximum.at(best, rc, pred)
        room = np.bincount(f.rows, minlength=runs) <= params.max_components
        eta, axis = _split_axis(sh)
        bad_c = _to_split(eta, nis, pred, best[rc], params) & room[rc]
        if not bad_c.any():
            break
        t = cand[bad_c]
        parent, c_means, c_covs, c_lw = _children(
            f.means[t], f.covs[t], f.log_weights[t], eta[bad_c], axis[bad_c], params
        )
        c_rows = f.rows[t][parent]
        keep = np.ones(len(f.rows), dtype=bool)
        keep[t] = False
        rows = np.concatenate([f.rows[keep], c_rows])
        order = np.argsort(rows, kind="stable")
        fresh = np.r_[np.zeros(len(rows) - len(c_rows), dtype=bool), np.ones(len(c_rows), dtype=bool)][order]
        f = Flat(
            rows[order],
            np.concatenate([f.means[keep], c_means])[order],
            np.concatenate([f.covs[keep], c_covs])[order],
            np.concatenate([f.log_weights[keep], c_lw])[order],
        )
        lin = _lin_take(_lin_concat([_lin_take(lin, keep), _linearize(position(c_means), c_rows, s, model)]), order)
    return f, lin


def shared_prior_runs(state: MixtureState, s: np.ndarray, model: MeasurementModel) -> np.ndarray:
    """The runs at the prior's grid (no update yet) that hold exactly the first such run's
    components, with the UAVs exactly where its are (the first step of a batch): their split
    tests differ only in z (`split_shared`). Empty unless at least two, and for a model with
    fields per run (whose `runs` is not the model itself), or for a state larger than the position."""
    fresh = np.flatnonzero(state.updates == 0)
    if fresh.size < 2 or model.runs(fresh[:2]) is not model or state.mean.shape[-1] != 2:
        return fresh[:0]
    a = fresh[0]
    same = (
        np.all(state.means[fresh] == state.means[a], axis=(1, 2))
        & np.all(state.covs[fresh] == state.covs[a], axis=(1, 2, 3))
        & np.all(state.log_weights[fresh] == state.log_weights[a], axis=1)
        & np.all(s[fresh] == s[a], axis=(1, 2))
    )
    group = fresh[same]
    return group if group.size >= 2 else fresh[:0]


def split_shared(f: Flat, lin: Linearization, z, s, model: MeasurementModel, params: GsfParams):
    """`split` of G runs that hold the same components f (one run: rows all 0) with the UAVs at
    the same s (1, N, 2), each with its own z (G, m), to the same bits. Only the NIS and the
    predicted weights depend on z: a component's children are the same in every run that
    splits it. So the components form one list of nodes (f's, then each round's children in
    split's order), each test is made once per node, and a run holds some of the nodes, in
    node order, which is split's order. -> the nodes (Flat, rows all 0), their Linearization,
    and held (G, nodes) bool."""
    g = len(z)
    nodes, node_lin = f, lin
    held = np.ones((g, len(f.rows)), dtype=bool)
    fresh = np.arange(len(f.rows))  # the nodes not tested yet
    best = np.full(g, -np.inf)
    for _ in range(params.max_splits):
        if fresh.size == 0:
            break
        cand = held[:, fresh]  # (G, F)
        sh = shape(nodes.means[fresh], nodes.covs[fresh], _lin_take(node_lin, fresh), s[[0] * fresh.size], model)
        nis, loglik = reach_nis(sh, z[:, None, :], model)  # (G, F)
        pred = np.where(cand, nodes.log_weights[fresh] + loglik, -np.inf)
        best = np.maximum(best, pred.max(axis=1))
        room = held.sum(axis=1) <= params.max_components
        eta, axis = _split_axis(sh)
        bad = _to_split(eta, nis, pred, best[:, None], params) & cand & room[:, None]
        if not bad.any():
            break
        t = np.flatnonzero(bad.any(axis=0))  # split in at least one run (index into fresh)
        parent, c_means, c_covs, c_lw = _children(
            nodes.means[fresh[t]], nodes.covs[fresh[t]], nodes.log_weights[fresh[t]], eta[t], axis[t], params
        )
        held[:, fresh] &= ~bad
        held = np.concatenate([held, bad[:, t[parent]]], axis=1)
        n = len(nodes.rows)
        fresh = np.arange(n, n + len(parent))
        nodes = Flat(
            np.zeros(n + len(parent), dtype=int),
            np.concatenate([nodes.means, c_means]),
            np.concatenate([nodes.covs, c_covs]),
            np.concatenate([nodes.log_weights, c_lw]),
        )
        node_lin = _lin_concat([node_lin, _linearize(c_means, np.zeros(len(parent), dtype=int), s, model)])
    return nodes, node_lin, held


# ------------------------------------------------------------------ steps 2 and 3: the update


class Outcome(NamedTuple):
    """One update of some runs (`runs`, in order): their components after it and the prune, and
    the mixture's innovation and its covariance (gsf_update)."""

    flat: Flat  # rows: indices of the batch's runs
    runs: np.ndarray  # (n,)
    innovation: np.ndarray  # (n, m) [m]
    innovation_cov: np.ndarray  # (n, m, m) [m^2]


def reweigh(rows, log_w, h, nu, s_cov, logdet, z, model: MeasurementModel, params: GsfParams):
    """Steps 2 and 3 past the components' EKF updates: rows (T,) non-decreasing, log_w (T,) the
    weights before, h (T, m) at the prior means, nu (T, m) and s_cov (T, m, m) the innovations
    and their covariances, logdet (T,) log det s_cov, z (n, m) the measurements of the n runs.
    -> keep (T,) bool (the components that stay), their new log-weights, the mixture's
    innovation (n, m) and its covariance (n, m, m)."""
    w_old = np.exp(log_w)
    z_hat = run_sum(w_old[:, None] * h, rows)
    run = _run_of(rows)
    dz = h - z_hat[run]
    s_mix = run_sum(w_old[:, None, None] * (s_cov + dz[:, :, None] * dz[:, None, :]), rows)
    log_w = run_log_normalize(log_w - 0.5 * (_quad(nu, s_cov) + logdet), rows)
    # (renormalized whether or not a component went, so that a run's bits never depend on its batch)
    top = np.maximum.reduceat(log_w, _starts(rows))[run]
    keep = (log_w >= np.log(params.prune)) | (log_w == top) if params.prune > 0.0 else np.ones(len(log_w), dtype=bool)
    return keep, run_log_normalize(log_w[keep], rows[keep]), model.residual(z, z_hat), s_mix


def update_components(f: Flat, lin: Linearization, z, model: MeasurementModel, params: GsfParams) -> Outcome:
    """Every component by the EKF at its linearization lin, reweighed and pruned (z (M, m), every
    run in f)."""
    upd = ekf_update_linearized(f.means, f.covs, z[f.rows], lin, model.runs(f.rows))
    s_cov = upd.innovation_cov
    keep, log_w, nu, s_mix = reweigh(
        f.rows, f.log_weights, lin.h, upd.innovation, s_cov, _logdet(s_cov), z, model, params
    )
    return Outcome(Flat(f.rows[keep], upd.mean[keep], upd.cov[keep], log_w), np.arange(len(z)), nu, s_mix)


def update_shared(
    nodes: Flat, lin: Linearization, held: np.ndarray, group: np.ndarray, z, model: MeasurementModel, params: GsfParams
) -> Outcome:
    """update_components of split_shared's components, to the same bits: the gain and the covariance
    once per node, the innovation per run and node, the mean only for what stays (group (G,) the
    runs, increasing; z (M, m) the batch's)."""
    gain, s_cov, new_cov = ekf_gain(nodes.covs, lin)
    logdet = _logdet(s_cov)
    run, node = np.nonzero(held)  # run-major, nodes in order
    rows = group[run]
    nu = model.residual(z[rows], lin.h[node])
    keep, log_w, nu_mix, s_mix = reweigh(
        rows, nodes.log_weights[node], lin.h[node], nu, s_cov[node], logdet[node], z[group], model, params
    )
    k = np.flatnonzero(keep)
    kn = node[k]
    flat = Flat(rows[k], ekf_correct(nodes.means[kn], gain[kn], nu[k]), new_cov[kn], log_w)
    return Outcome(flat, group, nu_mix, s_mix)


# ------------------------------------------------------------------ step 4: the collapse


def collapse(f: Flat, lin: Linearization, s, model: MeasurementModel, params: GsfParams, runs: int):
    """Replace every run whose measurement is linear across its mixture (module doc, step 4) by its
    moment-matched Gaussian. lin is the linearization at f's means; -> the new (Flat,
    Linearization), a collapsed run's at its mean."""
    count = np.bincount(f.rows, minlength=runs)
    multi_runs = np.flatnonzero(count > 1)
    if multi_runs.size == 0:
        return f, lin
    mean, cov = flat_moments(f)
    at = _linearize(position(mean[multi_runs]), multi_runs, s, model)  # at each multi run's mean
    multi = count[f.rows] > 1
    rows = f.rows[multi]
    run = _run_of(rows)  # index into multi_runs
    w = np.exp(f.log_weights[multi])
    dev, jvar = _collapse_terms(
        position(f.means[multi] - mean[rows]),
        lin.h[multi],
        lin.jac[multi],
        at,
        cholesky2(position_cov(cov[multi_runs])),
        run,
        model,
    )
    one = (run_sum(w * dev, rows) < params.merge) & (run_sum(w * jvar, rows) < params.turn)  # (multi runs,)
    if not one.any():
        return f, lin
    gone = np.zeros(runs, dtype=bool)
    gone[multi_runs[one]] = True
    drop = gone[f.rows]
    first = np.flatnonzero(drop & np.r_[True, f.rows[1:] != f.rows[:-1]])
    keep = ~drop
    keep[first] = True
    means, covs, log_w = f.means.copy(), f.covs.copy(), f.log_weights.copy()
    means[first], covs[first], log_w[first] = mean[f.rows[first]], cov[f.rows[first]], 0.0
    h, jac_all, noise = lin.h.copy(), lin.jac.copy(), lin.noise
    h[first], jac_all[first] = at.h[one], at.jac[one]
    if noise.ndim == 3:
        noise = noise.copy()
        noise[first] = at.noise[one]
    return Flat(f.rows[keep], means[keep], covs[keep], log_w[keep]), _lin_take(
        Linearization(h, jac_all, noise, None), keep
    )


def _collapse_terms(dm, h_i, jac_i, at: Linearization, chol, run, model: MeasurementModel):
    """Per component (T) of the mixtures tested: d^T R^-1 d with d = h(m_i) - h(m) - H (m_i - m), and
    how much the Jacobian turns and scales, |(H_i - H) L|^2 / |H L|^2 in the mixture's own metric
    (L L^T its covariance): the information on the band's position along itself comes from that,
    step after step. dm (T, 2) = m_i - m, h_i (T, m) and jac_i (T, m, 2) at m_i, `at` at the
    mixtures' means and chol their L (runs tested), run (T,) a component's index into those."""
    if h_i.shape[-1] == 1:  # entry by entry
        r = at.noise[..., 0, 0] if at.noise.ndim == 2 else at.noise[run, 0, 0]
        hx, hy = at.jac[:, 0, 0], at.jac[:, 0, 1]
        d = model.residual(h_i[:, 0], at.h[run, 0] + (hx[run] * dm[:, 0] + hy[run] * dm[:, 1]))
        l00, l10, l11 = chol[:, 0, 0], chol[:, 1, 0], chol[:, 1, 1]
        g0, g1 = hx * l00 + hy * l10, hy * l11
        ex, ey = jac_i[:, 0, 0] - hx[run], jac_i[:, 0, 1] - hy[run]
        e0, e1 = ex * l00[run] + ey * l10[run], ey * l11[run]
        return d * (d / r), (e0 * e0 + e1 * e1) / np.maximum((g0 * g0 + g1 * g1)[run], 1e-300)
    jac = at.jac[run]
    d = model.residual(h_i, at.h[run] + (jac @ dm[..., None])[..., 0])
    chol = chol[run]
    hl, dj = jac @ chol, (jac_i - jac) @ chol
    return (
        _quad(d, at.noise if at.noise.ndim == 2 else at.noise[run]),
        np.sum(dj * dj, axis=(-2, -1)) / np.maximum(np.sum(hl * hl, axis=(-2, -1)), 1e-300),
    )


# ------------------------------------------------------------------ one update


def _update_runs(state: MixtureState, z, s, model: MeasurementModel, params: GsfParams, due: np.ndarray) -> Outcome:
    """Collapse, split, update, reweigh and prune the components of every run of state; due (M,):
    the one-Gaussian runs to test for nonlinearity."""
    runs = len(state.mean)
    f = flatten(state)
    tests = position_model(model)
    f, lin = collapse(f, _linearize(position(f.means), f.rows, s, tests), s, tests, params, runs)
    check = (np.bincount(f.rows, minlength=runs) > 1) | due
    f, lin = split(f, lin, z, s, tests, params, check)
    if tests is not model:  # the update at the whole state's linearization
        lin = _linearize(f.means, f.rows, s, model)
    return update_components(f, lin, z, model, params)


def position_model(model: MeasurementModel) -> MeasurementModel:
    """The 2-D model the split and collapse tests use: `model` itself, or for a model of a larger state
    its position model: the base of transition.StateMeasurement (h of the position only), the planning
    model of the GNSS biases' (models.gnss_bias: the bias's variance in R). The tests ask how nonlinear
    h is across a component's position; the bias enters h nearly linearly (metres against kilometres)."""
    return model.position_model() if hasattr(model, "position_model") else model


def _update_shared(state: MixtureState, group: np.ndarray, z, s, model: MeasurementModel, params: GsfParams):
    """_update_runs of the runs `group` of shared_prior_runs (the same components and UAV positions),
    to the same bits: what does not depend on z once for all. -> (Outcome, the components before
    the prune, all runs)."""
    f = flatten(take_runs(state, group[:1]))
    s1 = s[group[:1]]
    f, lin = collapse(f, _linearize(f.means, f.rows, s1, model), s1, model, params, 1)
    nodes, node_lin, held = split_shared(f, lin, z[group], s1, model, params)
    return update_shared(nodes, node_lin, held, group, z, model, params), int(held.sum())


def _splits_now(mean, cov, z, s, model: MeasurementModel, params: GsfParams) -> np.ndarray:
    """(n,) bool: would `split` split these one-Gaussian runs (mean (n, 2), cov (n, 2, 2), z (n, m),
    s (n, N, 2), model of these runs)? The same test on the same numbers as split's first round."""
    mean, cov, model = position(mean), position_cov(cov), position_model(model)
    sh = shape(mean, cov, _linearize(mean, np.arange(len(mean)), s, model), s, model)
    nis, loglik = reach_nis(sh, z, model)
    # its predicted log-weight is 0 + loglik, the run's best
    return _to_split(_split_axis(sh)[0], nis, loglik, loglik, params)


def gsf_update(state: MixtureState, z, s, model: MeasurementModel, params: GsfParams):
    """Collapse, split, update, reweigh and prune (module doc).

    A run of one Gaussian that is not split is updated by ekf_update directly (the mixture code
    would give the same bits), so the mixture code sees only the runs that hold a mixture or
    split now; the first update of runs at the prior's grid is shared (split_shared).
    The innovation reported is z - sum w_i h(m_i), its covariance sum w_i (S_i + (h_i - z_hat)(h_i - z_hat)^T),
    with the weights before the update. Shapes as ekf_update."""
    runs = len(state.mean)
    updates = state.updates + 1
    # a run of one Gaussian is checked for nonlinearity every `recheck` updates only
    due = state.updates % params.recheck == 0
    ekf = np.isfinite(state.log_weights).sum(axis=1) == 1
    if (ekf & due).any():
        t = np.flatnonzero(ekf & due)
        ekf[t] = ~_splits_now(state.mean[t], state.cov[t], z[t], s[t], model.runs(t), params)
    if ekf.all():
        upd = ekf_update(state.mean, state.cov, z, s, model)
        return MixtureState(upd.mean, upd.cov, upd.mean[:, None], upd.cov[:, None], np.zeros((runs, 1)), updates), upd
    parts = []
    if ekf.any():
        e = np.flatnonzero(ekf)
        upd = ekf_update(state.mean[e], state.cov[e], z[e], s[e], model.runs(e))
        parts.append(Outcome(Flat(e, upd.mean, upd.cov, np.zeros(e.size)), e, upd.innovation, upd.innovation_cov))
    group = shared_prior_runs(state, s, model)
    if group.size:  # the first update of a batch, in slices of runs sized by the first one's components
        done, step = 0, max(1, SLICE // (8 * state.log_weights.shape[1]))
        while done < group.size:
            sl = group[done : done + step]
            out, held = _update_shared(state, sl, z, s, model, params)
            parts.append(out)
            done += sl.size
            step = max(1, 4 * SLICE * sl.size // max(held, 1))
        ekf[group] = True  # (done)
    rest = np.flatnonzero(~ekf)
    if rest.size:
        count = np.isfinite(state.log_weights[rest]).sum(axis=1)
        piece = (np.cumsum(count) - count) // SLICE  # slices of about SLICE components
        for sl in np.split(rest, np.flatnonzero(np.diff(piece)) + 1):
            sub = _update_runs(take_runs(state, sl), z[sl], s[sl], model.runs(sl), params, due[sl])
            parts.append(sub._replace(flat=sub.flat._replace(rows=sl[sub.flat.rows]), runs=sl))
    if len(parts) == 1:
        nu, s_mix = parts[0].innovation, parts[0].innovation_cov
    else:
        nu = np.empty((runs,) + parts[0].innovation.shape[1:])
        s_mix = np.empty((runs,) + parts[0].innovation_cov.shape[1:])
        for p in parts:
            nu[p.runs], s_mix[p.runs] = p.innovation, p.innovation_cov
    new = pack([p.flat for p in parts], runs, updates)
    return new, Update(new.mean, new.cov, nu, s_mix)


def gsf_memory_per_run(params: GsfParams) -> int:
    """Memory [bytes] per run (for sizing chunks of runs): the padded state, 8 doubles a slot, a
    few copies alive, for the tens of slots of the first updates (a run's count is bounded by
    `prune`); the update works in slices of runs of at most SLICE components, whatever the batch."""
    return 8 * 8 * 4 * min(params.max_components, 64)


register_estimator(
    "gsf", GsfParams, init=gsf_init, predict=gsf_predict, reset=gsf_reset, memory_per_run=gsf_memory_per_run
)(gsf_update)
