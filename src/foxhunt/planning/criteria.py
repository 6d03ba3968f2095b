"""Optimal-design criteria of the predicted posterior covariance (SPEC section 3).

A criterion J maps P+ (M, 2, 2) [m^2] to a value (M,) and its matrix gradient
dJ/dP+ (M, 2, 2). It is registered by name, so adding one is one function and
one decorator line. The gradient with respect to every UAV position then
follows for any criterion from the chain rule below.

Predicted posterior, with H evaluated at the current estimate p_hat and the
candidate UAV positions s:  Y = P^-^-1 + H^T R^-1 H,  P+ = Y^-1.
With W = P+ (dJ/dP+) P+ (symmetric), dJ = -<W, dY> = -2 <R^-1 H W, dH>.
Row j of H is u^1 - u^j with u^i = (p - s^i)/r^i, and
du^i/ds^i = -(I - u^i u^i^T) / r^i =: -G^i (horizontal u^i, slant r^i), so with
B = R^-1 H W (M, N-1, 2):
  dJ/ds^1 = 2 G^1 sum_j B_j,     dJ/ds^j = -2 G^j B_j   (j = 2..N).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from foxhunt import scalar2
from foxhunt.linalg import (
    det2,
    eig2_max,
    inv2,
    posterior_covariance,
    psd_solve,
    sym2,
    trace,
)
from foxhunt.models import tdoa

CriterionFn = Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]]
CRITERIA: dict[str, CriterionFn] = {}


def register_criterion(name: str) -> Callable[[CriterionFn], CriterionFn]:
    """Register fn(P+ (M, 2, 2)) -> (value (M,), dJ/dP+ (M, 2, 2)) under `name`."""

    def deco(fn: CriterionFn) -> CriterionFn:
        CRITERIA[name] = fn
        return fn

    return deco


@register_criterion("D")
def d_optimality(p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """det P+ [m^4]; d det P / dP = det P * P^-1."""
    d = det2(p)
    return d, d[..., None, None] * inv2(p)


@register_criterion("A")
def a_optimality(p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """trace P+ [m^2]; d trace P / dP = I."""
    return trace(p), np.broadcast_to(np.eye(2), p.shape)


@register_criterion("E")
def e_optimality(p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """lambda_max(P+) [m^2]; gradient v v^T with v the top eigenvector.

    Where the two eigenvalues meet lambda_max is not differentiable; v v^T for
    the chosen eigenvector is then a subgradient, not a gradient.
    """
    lam, v = eig2_max(p)
    return lam, v[..., :, None] * v[..., None, :]


def get_criterion(name: str) -> CriterionFn:
    try:
        return CRITERIA[name]
    except KeyError:
        raise ValueError(f"unknown criterion {name!r}; choose from {', '.join(CRITERIA)}") from None


def predicted_posterior(
    p_prior: np.ndarray, p_hat: np.ndarray, s: np.ndarray, z_uav: np.ndarray, z_e: float, r: np.ndarray
) -> np.ndarray:
    """P+(s) for candidate UAV positions s (..., N, 2), H at the estimate p_hat (..., 2).

    p_prior (..., 2, 2) [m^2] is P^- = P_{k-1} + Q; r (N-1, N-1) [m^2]. -> (..., 2, 2).
    Leading axes broadcast, so a grid of candidates can be evaluated at once.
    """
    h = tdoa.jacobian(p_hat, s, z_uav, z_e)
    return posterior_covariance(p_prior, h, r)


def criterion_value(
    name: str, p_prior: np.ndarray, p_hat: np.ndarray, s: np.ndarray, z_uav: np.ndarray, z_e: float, r: np.ndarray
) -> np.ndarray:
    """J(P+(s)); shapes as predicted_posterior; -> (...)."""
    return get_criterion(name)(predicted_posterior(p_prior, p_hat, s, z_uav, z_e, r))[0]


def criterion_gradient(
    name: str, p_prior: np.ndarray, p_hat: np.ndarray, s: np.ndarray, z_uav: np.ndarray, z_e: float, r: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """J(P+(s)) and its analytic gradient with respect to each UAV position.

    Returns value (M,) and grad (M, N, 2) [criterion units per m] (see module doc).
    """
    u, rng = tdoa.unit_vectors(p_hat, s, z_uav, z_e)
    h = tdoa.jacobian_from_units(u)
    p_post = posterior_covariance(p_prior, h, r)
    value, dj = get_criterion(name)(p_post)
    # W = P+ (dJ/dP+) P+ entry by entry (both symmetric 2x2)
    w = sym2(*scalar2.sandwich2(p_post[..., 0, 0], p_post[..., 0, 1], p_post[..., 1, 1],
                                dj[..., 0, 0], dj[..., 0, 1], dj[..., 1, 1]))
    return value, position_gradient(u, rng, h, w, r)


def position_gradient(u: np.ndarray, rng: np.ndarray, h: np.ndarray, w: np.ndarray, r: np.ndarray) -> np.ndarray:
    """Gradient with respect to every UAV position of a J with dJ/dY = -W (Y = P^-^-1 + H^T R^-1 H).

    u (..., N, 2) and rng (..., N) from tdoa.unit_vectors, h (..., N-1, 2)
    the Jacobian, w (..., 2, 2) symmetric, r (N-1, N-1). With B = R^-1 H W:
    dJ/ds^1 = 2 G^1 sum_j B_j, dJ/ds^j = -2 G^j B_j (module doc). -> (..., N, 2).
    Entry by entry (no matmul on the stacks of small matrices).
    """
    w00, w01, w11 = w[..., 0, 0, None], w[..., 0, 1, None], w[..., 1, 1, None]
    hw = np.stack(scalar2.sym_matvec2(w00, w01, w11, h[..., 0], h[..., 1]), axis=-1)  # H W, rows (..., N-1)
    if r.shape[-1] == 1:
        bw = hw / r[..., 0, 0]  # R^-1 H W, (..., 1, 2)
    else:
        bw = psd_solve(np.broadcast_to(r, hw.shape[:-2] + r.shape), hw)
    c = np.concatenate([np.sum(bw, axis=-2, keepdims=True), -bw], axis=-2)  # (..., N, 2)
    # 2 G^i c^i = 2 (c^i - u^i (u^i . c^i)) / r^i
    return np.stack(scalar2.los_gradient(u[..., 0], u[..., 1], rng, c[..., 0], c[..., 1]), axis=-1)
