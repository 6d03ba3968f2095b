"""A regularized particle filter for the static emitter (`[estimator] method = "pf"`).

It copes with the wide prior:
when one measurement's likelihood is so sharp that it would leave fewer than
ess_threshold * P effective particles (the first steps: a 3 km prior against a band a
few metres wide), it is applied in stages L^lambda_1, L^lambda_2, ... with
sum lambda = 1 (progressive correction, Oudjane & Musso 2000), each lambda the largest
keeping ESS >= ess_threshold * P; after every stage, and whenever the ESS falls below
the threshold, the particles are resampled (systematic) and moved by the Liu-West kernel
  x' = a x + (1 - a) mu + h L eps,  a = sqrt(1 - h^2),  L L^T = Sigma,  eps ~ N(0, I),
(mu, Sigma the weighted moments, h = (4 / ((d + 2) P))^(1 / (d + 4)), d = 2), which keeps
the mean and covariance of the cloud and gives the static state the diversity that no
process noise provides. Random numbers of run m come only from its own generator
SeedSequence(seed, spawn_key=(m, 1)), so run m is the same alone or in a batch and the TOA
noise stream (spawn_key=(m,)) is untouched.
"""

from __future__ import annotations

from typing import Annotated, NamedTuple

import numpy as np
from pydantic import Field

from foxhunt import random_streams
from foxhunt.estimators.base import EstimatorParams, Update, register_estimator
from foxhunt.linalg import cholesky_where, symmetrize
from foxhunt.models.base import MeasurementModel
from foxhunt.models.transition import TransitionModel


class PfParams(EstimatorParams):
    """`[estimator]` keys of the particle filter."""

    particles: Annotated[int, Field(ge=10, le=1_000_000)] = 2000  # particles per run
    """Particles per run."""
    ess_threshold: Annotated[float, Field(gt=0, le=1)] = 0.5  # resample when ESS < ess_threshold * particles
    """Resample when the effective sample size < ess_threshold * particles."""


class ParticleState(NamedTuple):
    """State of the particle filter; mean and cov are the weighted moments of the particles."""

    mean: np.ndarray  # (M, 2) [m]
    cov: np.ndarray  # (M, 2, 2) [m^2]
    particles: np.ndarray  # (M, P, 2) [m]
    log_weights: np.ndarray  # (M, P), normalized: logsumexp over P is 0
    rngs: tuple  # M numpy Generators, run m's is SeedSequence(seed, spawn_key=(m, 1))


def pf_memory_per_run(params: PfParams) -> int:
    """Memory [bytes] per run beyond the mean and covariance (for sizing chunks of runs): the
    particles, weights, predicted measurements and temporaries, about 24 doubles per particle."""
    return 8 * 24 * params.particles


PF_MAX_STAGES = 60  # progressive-correction stages per update at most (the last takes the rest)
_LAMBDA_BISECTIONS = 16  # bisection steps on log lambda (a schedule, not a precise value)


def pf_stream(seed: int, run_index: int) -> np.random.Generator:
    """The particle filter's random stream of run m (random_streams.PARTICLES): SeedSequence(seed, spawn_key=(m, 1))."""
    return random_streams.stream(seed, run_index, random_streams.PARTICLES)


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


def pf_init(prior_mean, prior_cov, run_indices, seed, params: PfParams) -> ParticleState:
    """P particles per run drawn from the prior N(prior_mean, prior_cov), equal weights."""
    rngs = tuple(pf_stream(seed, m) for m in run_indices)
    n, d = params.particles, np.shape(prior_mean)[-1]  # d = 2: the static emitter's position
    eps = np.stack([g.standard_normal((n, d)) for g in rngs]) if rngs else np.empty((0, n, d))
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


def _noise_factor(q: np.ndarray) -> np.ndarray:
    """A factor L of Q (n, n), L L^T = Q: the Cholesky factor, or for a singular Q (a held acceleration
    drives the 4-D constant-velocity state through rank 2) V sqrt(Lambda) of its eigendecomposition."""
    try:
        return np.linalg.cholesky(q)
    except np.linalg.LinAlgError:
        lam, v = np.linalg.eigh(q)
        return v * np.sqrt(np.clip(lam, 0.0, None))


def pf_predict(state: ParticleState, transition: TransitionModel, dt: float, params) -> ParticleState:
    """Every particle through the transition over dt [s]: x = f(x, dt) + w, w ~ N(0, Q(dt)) from the run's
    stream (for the static emitter's random walk x += w; nothing at all for Q = 0)."""
    q = transition.covar(dt)
    if not q.any():
        if transition.static:
            return state
        particles = transition.function(state.particles, dt)
    else:
        n = q.shape[-1]
        chol = np.broadcast_to(_noise_factor(q), (len(state.rngs), n, n))
        eps = np.stack([g.standard_normal(state.particles.shape[1:]) for g in state.rngs])
        particles = transition.function(state.particles, dt) + eps @ np.swapaxes(chol, -1, -2)
    mean, cov = particle_moments(particles, state.log_weights)  # the filter's own moments, not P + Q
    return state._replace(particles=particles, mean=mean, cov=cov)


def _log_likelihood(x, z, s, model: MeasurementModel, r_inv):
    """log N(z; h(x), R) up to a constant; x (M, P, 2), z (M, m), s (M, N, 2), r_inv (m, m) -> (M, P).
    Where R depends on the geometry (not model.constant_noise) it is R(x) at every particle, with its
    log-determinant (`_local_log_likelihood`), and r_inv is not used."""
    d = model.residual(z[:, None, :], model.predict(x, s[:, None, :, :]))
    if not model.constant_noise:
        return _local_log_likelihood(d, x, s, model)
    return -0.5 * np.sum(d * (d @ r_inv), axis=-1)


def _local_log_likelihood(d, x, s, model: MeasurementModel):
    """-(d^T R(x)^-1 d + log det R(x)) / 2 with R at every particle x (M, P, 2); d (M, P, m) = z - h(x)."""
    r = model.noise_cov(x, s[:, None, :, :])  # (M, P, m, m)
    return -0.5 * (np.sum(d * np.linalg.solve(r, d[..., None])[..., 0], axis=-1) + np.linalg.slogdet(r)[1])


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


def pf_update(state: ParticleState, z, s, model: MeasurementModel, params: PfParams):
    """Progressive-correction update of the regularized particle filter (see above).

    The innovation is z - sum w h(x) and its covariance sum w (h - z_hat)(h - z_hat)^T + R,
    over the predicted particles (R at the cloud's mean). Where R depends on the geometry the
    particles' likelihoods take R at each particle, with its log-determinant. Shapes as ekf_update."""
    particles, log_w = state.particles.copy(), state.log_weights.copy()
    m_runs, p = log_w.shape
    r = model.noise_cov(state.mean, s)  # at the cloud's mean: one R per run (for S; the weights take R(x))
    r_inv = np.linalg.inv(r)
    hx = model.predict(particles, s[:, None, :, :])
    z_hat, s_cov = particle_moments(hx, log_w)  # moments of the predicted measurements
    s_cov = s_cov + r
    nu = model.residual(z, z_hat)
    d = model.residual(z[:, None, :], hx)
    ll = (
        -0.5 * np.sum(d * (d @ r_inv), axis=-1)
        if model.constant_noise
        else _local_log_likelihood(d, particles, s, model)
    )

    collapsed = np.zeros(m_runs, dtype=bool)  # a run whose cloud lost every direction of spread
    target = params.ess_threshold * p
    h = kernel_bandwidth(p, particles.shape[-1])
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
        chol, ok = cholesky_where(sigma)
        collapsed[res[~ok]] = True
        moved = np.empty((res.size, p, particles.shape[-1]))
        for j, mm in enumerate(res):
            g = state.rngs[mm]
            idx = systematic_resample(log_w[mm], g.random())
            eps = g.standard_normal((p, particles.shape[-1]))
            moved[j] = a * particles[mm, idx] + (1.0 - a) * mu[j] + h * (eps @ chol[j].T)
        particles[res] = moved
        log_w[res] = -np.log(p)
        part = res[remaining[res] > 0.0]
        if part.size:
            ll[part] = _log_likelihood(particles[part], z[part], s[part], model.runs(part), r_inv)
    mean, cov = particle_moments(particles, log_w)
    # A collapsed cloud (one surviving particle: a singular covariance) would claim to know the
    # emitter exactly, and stay so: its update is reported not finite, so the gate keeps the
    # run's predicted cloud and flags the step degenerate.
    mean[collapsed] = np.nan
    new = ParticleState(mean, cov, particles, log_w, state.rngs)
    return new, Update(mean, cov, nu, s_cov)


register_estimator("pf", PfParams, init=pf_init, predict=pf_predict, reset=pf_reset, memory_per_run=pf_memory_per_run)(
    pf_update
)
