"""UAV position errors and receiver clock offsets in the simulation: their draws and the
bound with them.

Each UAV i reports the horizontal position s_k^i (what the planner commands and the filter is
given) while it is at s_k^i - e_k^i, where the TOAs are taken. The GNSS error is
  e_k^i = w_k^i + b_k^i,  w_k^i ~ N(0, sigma_w,i^2 I_2) white,
  b_k^i = phi_i b_{k-1}^i + sigma_b,i sqrt(1 - phi_i^2) xi_k^i,  phi_i = exp(-T / tau_i),  b_0^i ~ N(0, sigma_b,i^2 I_2),
a first-order Gauss-Markov bias of stationary std sigma_b,i and time constant tau_i (absent: 0).
The altitudes stay exact (a vertical GNSS error would enter the same way with dz).

The bound. To first order z_k = h(p; s_k - e_k) + n_k = h(p; s_k) - J_s e_k + n_k (J_s = dh/ds,
models.noisy_tdoa.sensor_jacobian). With white errors only, step k's information about p with
the sensor positions as nuisance parameters with their Gaussian prior is (Ho, Lu & Kovavisaruch
2007) the Schur complement of the joint Fisher information over [p, s_k],
  H^T R^-1 H - H^T R^-1 J_s (J_s^T R^-1 J_s + Sigma_w^-1)^-1 J_s^T R^-1 H = H^T (R + J_s Sigma_w J_s^T)^-1 H,
which the loop adds up (with the spread term of a range-dependent R, models.information.gaussian_information).
With a bias the errors are correlated in time and do not average out: the bound is then the
covariance recursion of the linear-Gaussian model over the augmented state [p, b^1..b^N]
(`BiasBound`, a Kalman covariance recursion at the truth: the posterior CRLB of the linearized
model), whose p block's inverse is J_k; it leaves out the small spread term of a range-dependent R.

Receiver clock offsets. Receiver i's clock is off by b_k^i [s] (each TOA late by it):
  b_k^i = b_0^i + sigma_d sqrt(T) sum_{l=1..k} xi_l^i,  b_0^i ~ N(0, sigma_b^2),
a constant offset (std sigma_b, `clock_offset_std`) plus an optional random walk (sigma_d,
`clock_drift_std` [s/sqrt(s)]). Only differences reach the range differences:
z_j = h_j + d_j + v_j with d_j = c (b^1 - b^j), so d ~ N(0, c^2 sigma_b^2 (I + 1 1^T)) at the
start (the TOA noise's structure, models.tdoa.noise_covariance) and its steps have covariance
c^2 sigma_d^2 T (I + 1 1^T). The bound over the joint state [p, d_2..d_N] (`ClockBound`, a Kalman
covariance recursion at the truth) takes the emitter's z (rows [H, I]) and, with a reference
emitter at a known position, the reference's z_ref = h(p_ref; s) + d + v_ref (rows [0, I]) as
separate information: with constant offsets the reference pins d over all the steps, which the
per-step differential calibration (models.noisy_tdoa.CalibratedTdoaModel, whose bound is
sum H^T (R + R_ref)^-1 H) gives away. Without a reference only d's prior limits it.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from foxhunt import random_streams
from foxhunt.linalg import inv2, symmetrize
from foxhunt.models.information import gaussian_information
from foxhunt.models.tdoa import noise_covariance


class PositionErrors(NamedTuple):
    """Per-UAV GNSS error parameters, each (N,)."""

    std: np.ndarray  # sigma_w [m], per horizontal axis, white per step
    bias_std: np.ndarray  # sigma_b [m], per horizontal axis, stationary std of the bias
    bias_tau: np.ndarray  # tau [s], the bias's time constant (inf where there is no bias)

    @property
    def has_bias(self) -> bool:
        return bool(np.any(self.bias_std > 0.0))

    def phi(self, dt: float) -> np.ndarray:
        """exp(-T / tau) (N,): the bias's correlation from one step to the next."""
        return np.exp(-dt / self.bias_tau)

    def total_var(self) -> np.ndarray:
        """sigma_w^2 + sigma_b^2 (N,) [m^2]: the variance of one step's error, per axis."""
        return self.std**2 + self.bias_std**2


def draw_offsets(seed: int, run_indices: np.ndarray, steps: int, dt: float, pe: PositionErrors) -> np.ndarray:
    """e_k^i (M, K, N, 2) [m] for k = 1..K (module doc), from run m's stream random_streams.POSITION_ERRORS:
    its standard_normal((2, K + 1, N, 2)), [0, 1:] the white draws, [1] b_0 and the bias's xi_k."""
    n = len(pe.std)
    draws = random_streams.normals(seed, run_indices, random_streams.POSITION_ERRORS, (2, steps + 1, n, 2))
    out = pe.std[:, None] * draws[:, 0, 1:]
    if not pe.has_bias:
        return out
    phi = pe.phi(dt)[:, None]
    kick = pe.bias_std[:, None] * np.sqrt(1.0 - phi * phi)
    b = pe.bias_std[:, None] * draws[:, 1, 0]
    for k in range(steps):
        b = phi * b + kick * draws[:, 1, k + 1]
        out[:, k] += b
    return out


class BiasBound:
    """The covariance recursion over [p, b^1..b^N] (module doc) for M runs: D = 2 + 2N.

    init: blockdiag(P_0, sigma_b^2 I); each step `step(h, js, noise)` predicts the bias
    (b <- phi b, P_bb <- phi^2 P_bb + (1 - phi^2) sigma_b^2) and updates with the linearized
    measurement z = H dp - J_s b + (white noise of covariance `noise`: R + J_s Sigma_w J_s^T),
    all at the truth. `information()` is J_k = (P_k)_pp^-1 (M, 2, 2)."""

    def __init__(self, prior_cov: np.ndarray, pe: PositionErrors, dt: float, runs: int):
        n = len(pe.std)
        var_b = np.repeat(pe.bias_std**2, 2)
        self.cov = np.zeros((runs, 2 + 2 * n, 2 + 2 * n))
        self.cov[:, :2, :2] = prior_cov
        self.cov[:, 2:, 2:] = np.diag(var_b)
        self.phi = np.r_[1.0, 1.0, np.repeat(pe.phi(dt), 2)]
        self.q = np.r_[0.0, 0.0, (1.0 - np.repeat(pe.phi(dt), 2) ** 2) * var_b]

    def step(self, h: np.ndarray, js: np.ndarray, noise: np.ndarray) -> None:
        """h (M, m, 2) = H, js (M, m, N, 2) = J_s, noise (M, m, m) or (m, m) [m^2], at the truth."""
        p = self.cov * self.phi[:, None] * self.phi[None, :]
        p[:, np.arange(len(self.q)), np.arange(len(self.q))] += self.q
        ha = np.concatenate([h, -js.reshape(js.shape[:-2] + (-1,))], axis=-1)  # (M, m, D)
        ph = p @ np.swapaxes(ha, -1, -2)
        s = ha @ ph + noise
        self.cov = symmetrize(p - ph @ np.linalg.solve(s, np.swapaxes(ph, -1, -2)))

    def information(self) -> np.ndarray:
        return inv2(self.cov[:, :2, :2])


class ClockErrors(NamedTuple):
    """The receivers' clock errors (module doc), the same law for every receiver."""

    offset_std: float  # sigma_b [s], the constant offset's std
    drift_std: float  # sigma_d [s/sqrt(s)], the random walk's (0: constant offsets)


def draw_clock_offsets(
    seed: int, run_indices: np.ndarray, steps: int, dt: float, n: int, ce: ClockErrors
) -> np.ndarray:
    """b_k^i (M, K, N) [s] for k = 1..K (module doc), from run m's stream random_streams.CLOCK_OFFSETS:
    its standard_normal((K + 1, N)), [0] b_0 / sigma_b and [1:] the random walk's xi_k."""
    draws = random_streams.normals(seed, run_indices, random_streams.CLOCK_OFFSETS, (steps + 1, n))
    out = np.broadcast_to(ce.offset_std * draws[:, :1], (len(run_indices), steps, n))
    if ce.drift_std > 0.0:
        return out + ce.drift_std * np.sqrt(dt) * np.cumsum(draws[:, 1:], axis=1)
    return out.copy()


class ClockBound:
    """The covariance recursion over [p, d_2..d_N] (module doc) for M runs: D = 2 + (N - 1).

    init: blockdiag(P_0, c^2 sigma_b^2 (I + 1 1^T)); each step `step(h, noise, ref_noise)` predicts
    d (P_dd += c^2 sigma_d^2 T (I + 1 1^T)) and updates with z = H dp + d + v (noise R) and, when
    ref_noise is given, z_ref = d + v_ref (noise R_ref), all at the truth. `information()` is
    J_k = (P_k)_pp^-1 (M, 2, 2) [1/m^2]."""

    def __init__(self, prior_cov: np.ndarray, ce: ClockErrors, dt: float, c: float, n: int, runs: int):
        self.m = n - 1
        self.cov = np.zeros((runs, 2 + self.m, 2 + self.m))
        self.cov[:, :2, :2] = prior_cov
        self.cov[:, 2:, 2:] = noise_covariance(n, ce.offset_std, c)
        self.q = noise_covariance(n, ce.drift_std * np.sqrt(dt), c)

    def step(self, h: np.ndarray, noise: np.ndarray, ref_noise: np.ndarray | None = None) -> None:
        """h (M, m, 2) = H; noise (M, m, m) or (m, m) = R and ref_noise R_ref [m^2] (None: no reference)."""
        m, runs = self.m, len(self.cov)
        p = self.cov.copy()
        p[:, 2:, 2:] += self.q
        eye = np.broadcast_to(np.eye(m), (runs, m, m))
        rows = np.concatenate([h, eye], axis=-1)  # (M, m, D): z's rows [H, I]
        r = np.broadcast_to(noise, (runs, m, m))
        if ref_noise is not None:  # z_ref's rows [0, I], its noise independent of z's
            rows = np.concatenate([rows, np.concatenate([np.zeros((runs, m, 2)), eye], axis=-1)], axis=-2)
            zero = np.zeros((runs, m, m))
            r = np.block([[r, zero], [zero, np.broadcast_to(ref_noise, (runs, m, m))]])
        ph = p @ np.swapaxes(rows, -1, -2)
        self.cov = symmetrize(p - ph @ np.linalg.solve(rows @ ph + r, np.swapaxes(ph, -1, -2)))

    def information(self) -> np.ndarray:
        return inv2(self.cov[:, :2, :2])


def calibrated_information(model, truth: np.ndarray, positions: np.ndarray, prior_cov: np.ndarray) -> np.ndarray:
    """The differential calibration's bound: J_k = P_0^-1 + sum_{l<=k} J(z_cal,l), the Fisher information
    of each step's calibrated measurement z_cal ~ N(h(p; s_l), R_cal(p, s_l)) (models.information.gaussian_information,
    with its spread term), for the model `model` (a CalibratedTdoaModel) at the truth. What a filter of
    z_cal can reach; ClockBound's J_k is at least this (it uses the same data without differencing).
    truth (M, 2) [m], positions (M, K, N, 2) [m] (s_1..s_K), prior_cov (2, 2) [m^2] -> (M, K+1, 2, 2) [1/m^2]."""
    lin = model.linearize(truth[:, None, :], positions)
    steps = gaussian_information(lin.jac, lin.noise, model.noise_jacobian(lin))  # (M, K, 2, 2)
    zero = np.zeros(steps.shape[:1] + (1,) + steps.shape[2:])
    return inv2(prior_cov) + np.concatenate([zero, np.cumsum(steps, axis=1)], axis=1)
