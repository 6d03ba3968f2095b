"""Estimators of the emitter position (SPEC section 2), registered by name.

Pure functions over batches: means (M, 2) [m], covariances (M, 2, 2) [m^2].
`ekf_predict` / `ekf_update` are the EKF; the registry (`get_estimator`) adds the
iterated EKF (`iekf`), the unscented KF (`ukf`) and a particle filter (`pf`), each a
state with `mean` and `cov` that the planners use, plus the chi-square gate (`Gate`).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np

from foxhunt import scalar2
from foxhunt.linalg import inv2, joseph_update, psd_solve, symmetrize
from foxhunt.models import tdoa


class Update(NamedTuple):
    """Result of one measurement update."""

    mean: np.ndarray  # (M, 2) [m]
    cov: np.ndarray  # (M, 2, 2) [m^2]
    innovation: np.ndarray  # (M, N-1) [m]
    innovation_cov: np.ndarray  # (M, N-1, N-1) [m^2]


def ekf_predict(cov: np.ndarray, q: np.ndarray | float = 0.0) -> np.ndarray:
    """Prediction for a stationary emitter: the mean is unchanged, P^- = P + Q.

    cov (M, 2, 2) [m^2]; q a scalar (Q = q I) or (2, 2) or (M, 2, 2) [m^2].
    """
    q = np.asarray(q, dtype=float)
    if q.ndim == 0:
        if q == 0.0:
            return cov
        q = q * np.eye(2)
    return symmetrize(cov + q)


def ekf_update(
    mean: np.ndarray,
    cov: np.ndarray,
    z: np.ndarray,
    s: np.ndarray,
    z_uav: np.ndarray,
    z_e: float,
    r: np.ndarray,
) -> Update:
    """EKF update with range differences z (M, N-1) [m] taken at UAV positions s (M, N, 2).

    nu = z - h(p_hat), S = H P H^T + R, K = P H^T S^-1 (by solving with S),
    p_hat += K nu, P = (I - K H) P (I - K H)^T + K R K^T, symmetrized.
    """
    u, ranges = tdoa.unit_vectors(mean, s, z_uav, z_e)  # one pass for H and h(p_hat)
    h = tdoa.jacobian_from_units(u)
    nu = z - tdoa.range_differences(ranges)
    if h.shape[-2] == 1 and cov.shape[-1] == 2:
        gain, s_cov = _gain_2x1(cov, h, r)
        new_mean = mean + gain[..., 0] * nu  # K nu with K (M, 2, 1), nu (M, 1)
    else:
        hp = h @ cov
        s_cov = hp @ np.swapaxes(h, -1, -2) + r
        gain = np.swapaxes(psd_solve(s_cov, hp), -1, -2)  # K = (S^-1 H P)^T since S, P symmetric
        new_mean = mean + (gain @ nu[..., None])[..., 0]
    new_cov = joseph_update(cov, gain, h, r)
    return Update(new_mean, new_cov, nu, s_cov)


def _gain_2x1(cov: np.ndarray, h: np.ndarray, r: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """K (M, 2, 1) and S (M, 1, 1) for one measurement (N = 2): g = P h^T, S = h g + r, K = g / S."""
    k0, k1, s = scalar2.gain_2x1(cov[..., 0, 0], cov[..., 0, 1], cov[..., 1, 1], h[..., 0, 0], h[..., 0, 1],
                                 r[..., 0, 0])
    gain = np.empty(s.shape + (2, 1))
    gain[..., 0, 0] = k0
    gain[..., 1, 0] = k1
    return gain, s[..., None, None]


def normalized_innovation_squared(nu: np.ndarray, s_cov: np.ndarray) -> np.ndarray:
    """nu^T S^-1 nu per run; nu (M, m), s_cov (M, m, m) -> (M,)."""
    return np.sum(nu * psd_solve(s_cov, nu[..., None])[..., 0], axis=-1)


# =============================================================================== registry
# An estimator is three pure batched functions over a state whose `mean` (M, 2) [m]
# and `cov` (M, 2, 2) [m^2] are what the planners and criteria use:
#   init(prior_mean (2,), prior_cov (2, 2), run_indices (M,), seed, params) -> state
#   predict(state, q, params) -> state            (P^- = P + Q for a stationary emitter)
#   update(state, z, s, z_uav, z_e, r, params) -> (state, Update)
# Update.innovation / innovation_cov are the predicted ones (before this update), so the
# gate and the NIS mean the same for every estimator.


class GaussianState(NamedTuple):
    """State of a Gaussian filter (EKF, IEKF, UKF)."""

    mean: np.ndarray  # (M, 2) [m]
    cov: np.ndarray  # (M, 2, 2) [m^2]


class ParticleState(NamedTuple):
    """State of the particle filter; mean and cov are the weighted moments of the particles."""

    mean: np.ndarray  # (M, 2) [m]
    cov: np.ndarray  # (M, 2, 2) [m^2]
    particles: np.ndarray  # (M, P, 2) [m]
    log_weights: np.ndarray  # (M, P), normalized: logsumexp over P is 0
    rngs: tuple  # M numpy Generators, run m's is SeedSequence(seed, spawn_key=(m, 1))


@dataclass(frozen=True)
class Params:
    """Tuning of the estimators (the `[estimator]` keys); each estimator reads its own."""

    iterations: int = 10  # IEKF: at most this many Gauss-Newton iterations
    tolerance: float = 1e-3  # IEKF: stop when the iterate moves less [m]
    line_search: bool = True  # IEKF: halve the Gauss-Newton step until the MAP cost decreases
    alpha: float = 1.0  # UKF: Merwe scaled sigma points
    beta: float = 2.0
    kappa: float = 1.0
    particles: int = 2000  # PF: particles per run
    ess_threshold: float = 0.5  # PF: resample when ESS < ess_threshold * P


@dataclass(frozen=True)
class Estimator:
    name: str
    init: Callable
    predict: Callable
    update: Callable
    reset: Callable  # reset(state, idx (runs), prior_mean, prior_cov, params) -> state: those runs restart


ESTIMATORS: dict[str, Estimator] = {}


def register_estimator(name: str, init: Callable | None = None, predict: Callable | None = None,
                       reset: Callable | None = None):  # fmt: skip
    """Register update(state, z, s, z_uav, z_e, r, params) -> (state, Update) under `name`.

    init, predict and reset default to the Gaussian ones (prior as given; P^- = P + Q).
    """

    def deco(update: Callable) -> Callable:
        ESTIMATORS[name] = Estimator(
            name, init or gaussian_init, predict or gaussian_predict, update, reset or gaussian_reset
        )
        return update

    return deco


def working_bytes(name: str, params: Params) -> int:
    """Memory an estimator works with per run [bytes] beyond the mean and covariance
    (for sizing chunks of runs): the particle filter's particles, weights, predicted
    measurements and temporaries, about 24 doubles per particle."""
    return 8 * 24 * params.particles if name == "pf" else 0


def get_estimator(name: str) -> Estimator:
    try:
        return ESTIMATORS[name]
    except KeyError:
        raise ValueError(f"unknown estimator {name!r}; choose from {', '.join(ESTIMATORS)}") from None


def gaussian_init(prior_mean, prior_cov, run_indices, seed, params) -> GaussianState:
    m = len(run_indices)
    return GaussianState(np.broadcast_to(prior_mean, (m, 2)).copy(), np.broadcast_to(prior_cov, (m, 2, 2)).copy())


def gaussian_predict(state: GaussianState, q, params) -> GaussianState:
    return state._replace(cov=ekf_predict(state.cov, q))


def gaussian_reset(state: GaussianState, idx, prior_mean, prior_cov, params) -> GaussianState:
    mean, cov = state.mean.copy(), state.cov.copy()
    mean[idx], cov[idx] = prior_mean, prior_cov
    return GaussianState(mean, cov)


def take_runs(state, idx):
    """The sub-state of runs idx (the generators are shared, so drawing from them advances the originals)."""
    return type(state)(*[a[idx] if isinstance(a, np.ndarray) else tuple(a[i] for i in idx) for a in state])


def put_runs(state, idx, sub):
    """A copy of `state` with runs idx replaced by `sub` (as from take_runs)."""
    out = []
    for a, b in zip(state, sub):
        if isinstance(a, np.ndarray):
            a = a.copy()
            a[idx] = b
        out.append(a)
    return type(state)(*out)


def gate_threshold(probability: float | None, dim: int) -> float:
    """Chi-square gate on the NIS: reject when NIS > chi2.ppf(probability, dim); None = off (inf)."""
    if probability is None:
        return np.inf
    from scipy import stats

    return float(stats.chi2.ppf(probability, dim))


def gated_update(est: Estimator, state, z, s, z_uav, z_e, r, params, threshold: float = np.inf):
    """One update with the chi-square gate: a run whose NIS exceeds `threshold` keeps its
    predicted state (the whole measurement vector is skipped for that run-step).

    Returns (state, Update, nis (M,), rejected (M,) bool).
    """
    new, upd = est.update(state, z, s, z_uav, z_e, r, params)
    nis = normalized_innovation_squared(upd.innovation, upd.innovation_cov)
    rejected = nis > threshold
    if rejected.any():
        new = _select(rejected, state, new)
    return new, upd, nis, rejected


@dataclass
class Gate:
    """The chi-square gate of one batch of runs, with lock-out recovery.

    A run whose NIS exceeds `threshold` skips the update (keeps its predicted state). An
    estimator that took in an outlier in the first steps, while the prior is too wide for
    any gate to tell it apart, can end up sure of a wrong place and reject every later
    measurement; so after `patience` consecutive rejections (0 = never) the run's estimator
    restarts from the prior and takes in the current measurement ungated.
    """

    probability: float | None  # chi-square probability of the gate; None = off
    patience: int
    prior_mean: np.ndarray  # (2,) [m]
    prior_cov: np.ndarray  # (2, 2) [m^2]
    streak: np.ndarray  # (M,) consecutive rejections so far
    _thresholds: dict = field(default_factory=dict, repr=False)  # measurement size -> threshold

    @classmethod
    def make(cls, probability: float | None, patience: int, prior_mean, prior_cov, runs: int) -> "Gate":
        return cls(probability, patience, prior_mean, prior_cov, np.zeros(runs, dtype=int))

    def threshold(self, dim: int) -> float:
        """gate_threshold for dim range differences (flight data may have fewer than N - 1)."""
        if dim not in self._thresholds:
            self._thresholds[dim] = gate_threshold(self.probability, dim)
        return self._thresholds[dim]

    def update(self, est: Estimator, state, z, s, z_uav, z_e, r, params):
        """gated_update with the restart; returns (state, Update, nis, rejected, restarted) (M,)."""
        new, upd, nis, rejected = gated_update(est, state, z, s, z_uav, z_e, r, params, self.threshold(z.shape[-1]))
        self.streak = np.where(rejected, self.streak + 1, 0)
        restarted = np.zeros_like(rejected)
        if self.patience > 0 and np.any(self.streak >= self.patience):
            idx = np.flatnonzero(self.streak >= self.patience)
            sub = est.reset(take_runs(state, idx), slice(None), self.prior_mean, self.prior_cov, params)
            sub, _ = est.update(sub, z[idx], s[idx], _rows(z_uav, idx), z_e, r, params)
            new = put_runs(new, idx, sub)
            rejected[idx], restarted[idx], self.streak[idx] = False, True, 0
        return new, upd, nis, rejected, restarted


def _select(mask: np.ndarray, old, new):
    """Per run: `old` where mask (M,), else `new`; every array field of the state (run axis first)."""
    out = []
    for a, b in zip(old, new):
        if isinstance(b, np.ndarray):
            out.append(np.where(mask.reshape(mask.shape + (1,) * (b.ndim - 1)), a, b))
        else:
            out.append(b)  # e.g. the generators: they advanced either way
    return type(new)(*out)


# =============================================================================== EKF


@register_estimator("ekf")
def _ekf(state: GaussianState, z, s, z_uav, z_e, r, params):
    upd = ekf_update(state.mean, state.cov, z, s, z_uav, z_e, r)
    return GaussianState(upd.mean, upd.cov), upd


# =============================================================================== IEKF


def gauss_newton_update(
    mean, cov, z, r, h_fn, jac_fn, iterations: int = 10, tolerance: float = 1e-3, line_search: bool = True
) -> Update:
    """Iterated EKF update: Gauss-Newton on the MAP of prior N(mean, cov) x likelihood N(z; h(p), R),
    i.e. the minimum of f(x) = (x - mean)^T P^-1 (x - mean) + (z - h(x))^T R^-1 (z - h(x)).

    From x_0 = mean, with H_i = H(x_i), K_i = P H_i^T (H_i P H_i^T + R)^-1, the Gauss-Newton point
      g_i = mean + K_i (z - h(x_i) - H_i (mean - x_i)),
    and x_{i+1} = x_i + t (g_i - x_i), where with `line_search` t is halved (up to 30 times)
    until f(x_{i+1}) <= f(x_i) (damped Gauss-Newton: from a wide prior the full step can
    overshoot far along the range-difference band), else t = 1. Stops when
    |x_{i+1} - x_i| < tolerance [m] (per run; a converged run is frozen, so a run's result
    does not depend on the batch) or after `iterations` steps. The covariance is the Joseph
    form with the last K_i, H_i. One iteration without the line search is the EKF; for a
    linear h the first step is the Kalman filter's. The innovation returned is the EKF's
    (at the prior mean).
    mean (M, 2), cov (M, 2, 2), z (M, m), r (m, m); h_fn(x (M, 2)) -> (M, m),
    jac_fn(x) -> (M, m, 2).
    """
    p_inv = inv2(cov)
    r_b = np.broadcast_to(r, z.shape[:-1] + r.shape)

    def cost(x, hx):
        e, d = (x - mean)[..., None], (z - hx)[..., None]
        return np.sum(e * (p_inv @ e), axis=(-2, -1)) + np.sum(d * psd_solve(r_b, d), axis=(-2, -1))

    x = mean
    active = np.ones(mean.shape[0], dtype=bool)
    for i in range(iterations):
        h = jac_fn(x)
        hx = h_fn(x)
        hp = h @ cov
        s_cov = hp @ np.swapaxes(h, -1, -2) + r
        gain = np.swapaxes(psd_solve(s_cov, hp), -1, -2)
        resid = z - hx - (h @ (mean - x)[..., None])[..., 0]
        x_new = mean + (gain @ resid[..., None])[..., 0]
        if line_search:
            f_old, step, t = cost(x, hx), x_new - x, np.ones(len(x))
            f_new = cost(x_new, h_fn(x_new))
            for _ in range(30):
                worse = f_new > f_old
                if not worse.any():
                    break
                t = np.where(worse, 0.5 * t, t)
                x_try = x + t[:, None] * step
                f_new = np.where(worse, cost(x_try, h_fn(x_try)), f_new)
            x_new = x + t[:, None] * step
        if i == 0:
            nu0, s0, h_last, k_last = z - hx, s_cov, h, gain
        else:
            a = active[:, None, None]
            h_last, k_last = np.where(a, h, h_last), np.where(a, gain, k_last)
        moved = np.linalg.norm(x_new - x, axis=-1)
        x = np.where(active[:, None], x_new, x)
        active = active & (moved >= tolerance)
        if not active.any():
            break
    return Update(x, joseph_update(cov, k_last, h_last, r), nu0, s0)


def iekf_update(
    mean, cov, z, s, z_uav, z_e, r, iterations: int = 10, tolerance: float = 1e-3, line_search: bool = True
) -> Update:
    """Iterated EKF update with the range differences (gauss_newton_update); shapes as ekf_update."""
    return gauss_newton_update(
        mean, cov, z, r,
        lambda x: tdoa.predict(x, s, z_uav, z_e),
        lambda x: tdoa.jacobian(x, s, z_uav, z_e),
        iterations, tolerance, line_search,
    )  # fmt: skip


@register_estimator("iekf")
def _iekf(state: GaussianState, z, s, z_uav, z_e, r, params: Params):
    upd = iekf_update(
        state.mean, state.cov, z, s, z_uav, z_e, r, params.iterations, params.tolerance, params.line_search
    )
    return GaussianState(upd.mean, upd.cov), upd


# =============================================================================== UKF


def merwe_weights(n: int, alpha: float, beta: float, kappa: float) -> tuple[np.ndarray, np.ndarray, float]:
    """Van der Merwe's scaled sigma-point weights: lambda = alpha^2 (n + kappa) - n;
    Wm_0 = lambda / (n + lambda), Wc_0 = Wm_0 + 1 - alpha^2 + beta, W_i = 1 / (2 (n + lambda)).
    Returns wm (2n+1,), wc (2n+1,), lambda."""
    lam = alpha**2 * (n + kappa) - n
    wm = np.full(2 * n + 1, 0.5 / (n + lam))
    wc = wm.copy()
    wm[0] = lam / (n + lam)
    wc[0] = wm[0] + 1.0 - alpha**2 + beta
    return wm, wc, lam


def sigma_points(mean: np.ndarray, cov: np.ndarray, lam: float) -> np.ndarray:
    """chi_0 = x, chi_{1..n} = x + L_i, chi_{n+1..2n} = x - L_i, with L_i the columns of
    the Cholesky factor of (n + lambda) P. mean (M, n), cov (M, n, n) -> (M, 2n+1, n)."""
    n = mean.shape[-1]
    cols = np.swapaxes(np.linalg.cholesky((n + lam) * cov), -1, -2)  # row i = column i of L
    x = mean[..., None, :]
    return np.concatenate([x, x + cols, x - cols], axis=-2)


def ukf_update(mean, cov, z, s, z_uav, z_e, r, alpha=1.0, beta=2.0, kappa=1.0) -> Update:
    """Unscented update with Merwe scaled sigma points of N(mean, cov):
    z_hat = sum Wm h(chi), S = sum Wc (h - z_hat)(h - z_hat)^T + R,
    C = sum Wc (chi - x)(h - z_hat)^T, K = C S^-1, x += K (z - z_hat), P -= K S K^T.
    Shapes as ekf_update."""
    wm, wc, lam = merwe_weights(mean.shape[-1], alpha, beta, kappa)
    chi = sigma_points(mean, cov, lam)  # (M, 5, 2)
    hs = tdoa.predict(chi, s[..., None, :, :], z_uav, z_e)  # (M, 5, N-1)
    z_hat = np.einsum("j,mjk->mk", wm, hs)
    dz = hs - z_hat[..., None, :]
    dx = chi - mean[..., None, :]
    s_cov = np.einsum("j,mja,mjb->mab", wc, dz, dz) + r
    cross = np.einsum("j,mja,mjb->mab", wc, dx, dz)  # (M, 2, N-1)
    gain = np.swapaxes(psd_solve(s_cov, np.swapaxes(cross, -1, -2)), -1, -2)
    nu = z - z_hat
    new_mean = mean + (gain @ nu[..., None])[..., 0]
    new_cov = symmetrize(cov - gain @ s_cov @ np.swapaxes(gain, -1, -2))
    return Update(new_mean, new_cov, nu, s_cov)


@register_estimator("ukf")
def _ukf(state: GaussianState, z, s, z_uav, z_e, r, params: Params):
    upd = ukf_update(state.mean, state.cov, z, s, z_uav, z_e, r, params.alpha, params.beta, params.kappa)
    return GaussianState(upd.mean, upd.cov), upd


# =============================================================================== particle filter
# A regularized particle filter for the static emitter that copes with the wide prior:
# when one measurement's likelihood is so sharp that it would leave fewer than
# ess_threshold * P effective particles (the first steps: a 3 km prior against a band a
# few metres wide), it is applied in stages L^lambda_1, L^lambda_2, ... with
# sum lambda = 1 (progressive correction, Oudjane & Musso 2000), each lambda the largest
# keeping ESS >= ess_threshold * P; after every stage, and whenever the ESS falls below
# the threshold, the particles are resampled (systematic) and moved by the Liu-West kernel
#   x' = a x + (1 - a) mu + h L eps,  a = sqrt(1 - h^2),  L L^T = Sigma,  eps ~ N(0, I),
# (mu, Sigma the weighted moments, h = (4 / ((d + 2) P))^(1 / (d + 4)), d = 2), which keeps
# the mean and covariance of the cloud and gives the static state the diversity that no
# process noise provides. Random numbers of run m come only from its own generator
# SeedSequence(seed, spawn_key=(m, 1)), so run m is the same alone or in a batch and the TOA
# noise stream (spawn_key=(m,)) is untouched.

PF_MAX_STAGES = 60  # progressive-correction stages per update at most (the last takes the rest)
_LAMBDA_BISECTIONS = 16  # bisection steps on log lambda (a schedule, not a precise value)


def pf_stream(seed: int, run_index: int) -> np.random.Generator:
    """The particle filter's random stream of run m: SeedSequence(seed, spawn_key=(m, 1))."""
    return np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(int(run_index), 1)))


def particle_moments(particles: np.ndarray, log_weights: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Weighted mean (M, d) and covariance (M, d, d); particles (M, P, d), normalized log-weights (M, P)."""
    w = np.exp(log_weights)[..., None]
    mean = np.sum(w * particles, axis=-2)
    d = particles - mean[:, None, :]
    return mean, symmetrize(np.einsum("mpa,mpb->mab", w * d, d))


def log_normalize(log_weights: np.ndarray) -> np.ndarray:
    """Log-weights (..., P) shifted so that sum exp = 1."""
    top = log_weights.max(axis=-1, keepdims=True)
    return log_weights - (top + np.log(np.sum(np.exp(log_weights - top), axis=-1, keepdims=True)))


def effective_sample_size(log_weights: np.ndarray) -> np.ndarray:
    """ESS = (sum w)^2 / sum w^2 from unnormalized log-weights (..., P) -> (...)."""
    w = np.exp(log_weights - log_weights.max(axis=-1, keepdims=True))
    return np.sum(w, axis=-1) ** 2 / np.sum(w * w, axis=-1)


def kernel_bandwidth(p: int, d: int = 2) -> float:
    """Optimal Gaussian-kernel bandwidth for P particles in d dimensions."""
    return (4.0 / ((d + 2) * p)) ** (1.0 / (d + 4))


def systematic_resample(log_weights: np.ndarray, u: float) -> np.ndarray:
    """Indices (P,) of one run's systematic resample; log_weights (P,), u in [0, 1)."""
    p = log_weights.shape[-1]
    cdf = np.cumsum(np.exp(log_weights - log_weights.max()))
    idx = np.searchsorted(cdf, (u + np.arange(p)) * (cdf[-1] / p), side="right")
    return np.minimum(idx, p - 1)


def _rows(a, idx):
    """a[idx] for per-run arrays; shared (non-batched) arrays pass through."""
    a = np.asarray(a)
    return a[idx] if a.ndim >= 2 else a


def pf_init(prior_mean, prior_cov, run_indices, seed, params: Params) -> ParticleState:
    """P particles per run drawn from the prior N(prior_mean, prior_cov), equal weights."""
    rngs = tuple(pf_stream(seed, m) for m in run_indices)
    n = params.particles
    eps = np.stack([g.standard_normal((n, 2)) for g in rngs]) if rngs else np.empty((0, n, 2))
    particles = np.asarray(prior_mean, float) + eps @ np.linalg.cholesky(prior_cov).T
    log_w = np.full(particles.shape[:2], -np.log(n))
    return ParticleState(*particle_moments(particles, log_w), particles, log_w, rngs)


def pf_reset(state: ParticleState, idx, prior_mean, prior_cov, params) -> ParticleState:
    """Runs idx restart from particles drawn from the prior with their own generators."""
    sel = np.arange(len(state.rngs))[idx]
    fresh = np.stack([state.rngs[i].standard_normal(state.particles.shape[1:]) for i in sel])
    particles, log_w = state.particles.copy(), state.log_weights.copy()
    particles[sel] = np.asarray(prior_mean, float) + fresh @ np.linalg.cholesky(prior_cov).T
    log_w[sel] = -np.log(particles.shape[1])
    return ParticleState(*particle_moments(particles, log_w), particles, log_w, state.rngs)


def pf_predict(state: ParticleState, q, params) -> ParticleState:
    """Random walk x += w, w ~ N(0, Q) (nothing for Q = 0); q as ekf_predict."""
    q = np.asarray(q, dtype=float)
    if q.ndim == 0:
        if q == 0.0:
            return state
        q = q * np.eye(2)
    chol = np.broadcast_to(np.linalg.cholesky(q), (len(state.rngs), 2, 2))
    eps = np.stack([g.standard_normal(state.particles.shape[1:]) for g in state.rngs])
    particles = state.particles + eps @ np.swapaxes(chol, -1, -2)
    mean, cov = particle_moments(particles, state.log_weights)  # the filter's own moments, not P + Q
    return state._replace(particles=particles, mean=mean, cov=cov)


def _log_likelihood(x, z, s, z_uav, z_e, r_inv):
    """log N(z; h(x), R) up to a constant; x (M, P, 2), z (M, N-1), s (M, N, 2) -> (M, P)."""
    d = z[:, None, :] - tdoa.predict(x, s[:, None, :, :], z_uav, z_e)
    return -0.5 * np.sum(d * (d @ r_inv), axis=-1)


def _stage_lambda(log_w, ll, remaining, target):
    """Largest lambda in (0, remaining] with ESS(log_w + lambda ll) >= target, per run
    (bisection on log lambda down to 1e-12 remaining; the smallest if none qualifies)."""
    lam = remaining.copy()
    short = np.flatnonzero(effective_sample_size(log_w + remaining[:, None] * ll) < target)
    if short.size:
        lw, l1 = log_w[short], ll[short]
        hi = np.log(remaining[short])
        lo = hi + np.log(1e-12)  # ESS(lo) ~ P: qualifies in practice
        for _ in range(_LAMBDA_BISECTIONS):
            mid = 0.5 * (lo + hi)
            ok = effective_sample_size(lw + np.exp(mid)[:, None] * l1) >= target
            lo, hi = np.where(ok, mid, lo), np.where(ok, hi, mid)
        lam[short] = np.exp(lo)
    return lam


def pf_update(state: ParticleState, z, s, z_uav, z_e, r, params: Params):
    """Progressive-correction update of the regularized particle filter (see above).

    The innovation is z - sum w h(x) and its covariance sum w (h - z_hat)(h - z_hat)^T + R,
    over the predicted particles. Shapes as ekf_update."""
    particles, log_w = state.particles.copy(), state.log_weights.copy()
    m_runs, p = log_w.shape
    r_inv = np.linalg.inv(r)
    hx = tdoa.predict(particles, s[:, None, :, :], z_uav, z_e)
    z_hat, s_cov = particle_moments(hx, log_w)  # moments of the predicted measurements
    s_cov = s_cov + r
    nu = z - z_hat
    d = z[:, None, :] - hx
    ll = -0.5 * np.sum(d * (d @ r_inv), axis=-1)

    target = params.ess_threshold * p
    h = kernel_bandwidth(p)
    a = np.sqrt(1.0 - h * h)
    remaining = np.ones(m_runs)
    for stage in range(PF_MAX_STAGES):
        act = np.flatnonzero(remaining > 0.0)
        if act.size == 0:
            break
        rem = remaining[act]
        lam = rem if stage == PF_MAX_STAGES - 1 else _stage_lambda(log_w[act], ll[act], rem, target)
        done = lam >= rem
        lw = log_normalize(log_w[act] + lam[:, None] * ll[act])
        log_w[act] = lw
        remaining[act] = np.where(done, 0.0, rem - lam)
        # resample after a partial stage, or when the weights have degenerated
        need = (~done) | (effective_sample_size(lw) < target)
        res = act[need]
        if res.size == 0:
            continue
        mu, sigma = particle_moments(particles[res], log_w[res])
        chol = np.linalg.cholesky(sigma)
        moved = np.empty((res.size, p, 2))
        for j, mm in enumerate(res):
            g = state.rngs[mm]
            idx = systematic_resample(log_w[mm], g.random())
            eps = g.standard_normal((p, 2))
            moved[j] = a * particles[mm, idx] + (1.0 - a) * mu[j] + h * (eps @ chol[j].T)
        particles[res] = moved
        log_w[res] = -np.log(p)
        part = res[remaining[res] > 0.0]
        if part.size:
            ll[part] = _log_likelihood(particles[part], _rows(z, part), _rows(s, part), _rows(z_uav, part), z_e, r_inv)
    mean, cov = particle_moments(particles, log_w)
    new = ParticleState(mean, cov, particles, log_w, state.rngs)
    return new, Update(mean, cov, nu, s_cov)


register_estimator("pf", init=pf_init, predict=pf_predict, reset=pf_reset)(pf_update)
