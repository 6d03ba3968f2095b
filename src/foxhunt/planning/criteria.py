"""Optimal-design criteria of the predicted posterior covariance (SPEC section 3).

A criterion J maps P+ (M, 2, 2) [m^2] to a value (M,) and its matrix gradient
dJ/dP+ (M, 2, 2). It is registered by name, so adding one is one function and
one decorator line. The gradient with respect to every UAV position then
follows for any criterion from the chain rule below.

Predicted posterior, with H evaluated at the current estimate p_hat and the
candidate UAV positions s:  Y = P^-^-1 + H^T R^-1 H,  P+ = Y^-1.
With W = P+ (dJ/dP+) P+ (symmetric), dJ = -<W, dY> = -2 <R^-1 H W, dH>.
So dJ/dH = -2 R^-1 H W, and the measurement model carries that to the UAV
positions (its `position_vjp`, dH/ds). For TDOA, row j of H is u^1 - u^j with
u^i = (p - s^i)/r^i and du^i/ds^i = -(I - u^i u^i^T) / r^i =: -G^i (horizontal
u^i, slant r^i), so with B = R^-1 H W (M, N-1, 2):
  dJ/ds^1 = 2 G^1 sum_j B_j,     dJ/ds^j = -2 G^j B_j   (j = 2..N).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from foxhunt import closed_forms
from foxhunt.linalg import (
    det2,
    eig2_max,
    inv2,
    posterior_covariance,
    psd_solve,
    sym2,
    trace,
)
from foxhunt.models.base import Linearization, MeasurementModel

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


def predicted_posterior(p_prior: np.ndarray, p_hat: np.ndarray, s: np.ndarray, model: MeasurementModel) -> np.ndarray:
    """P+(s) for candidate UAV positions s (..., N, 2), H at the estimate p_hat (..., 2).

    p_prior (..., 2, 2) [m^2] is P^- = P_{k-1} + Q; model gives H and R. -> (..., 2, 2).
    Leading axes broadcast, so a grid of candidates can be evaluated at once.
    """
    lin = model.linearize(p_hat, s)
    return posterior_covariance(p_prior, lin.jac, lin.noise)


def criterion_value(
    name: str, p_prior: np.ndarray, p_hat: np.ndarray, s: np.ndarray, model: MeasurementModel
) -> np.ndarray:
    """J(P+(s)); shapes as predicted_posterior; -> (...)."""
    return get_criterion(name)(predicted_posterior(p_prior, p_hat, s, model))[0]


def criterion_gradient(
    name: str, p_prior: np.ndarray, p_hat: np.ndarray, s: np.ndarray, model: MeasurementModel
) -> tuple[np.ndarray, np.ndarray]:
    """J(P+(s)) and its analytic gradient with respect to each UAV position.

    Returns value (M,) and grad (M, N, 2) [criterion units per m] (see module doc).
    """
    lin = model.linearize(p_hat, s)
    p_post = posterior_covariance(p_prior, lin.jac, lin.noise)
    value, dj = get_criterion(name)(p_post)
    return value, position_gradient(model, lin, sandwich2(p_post, dj))


def sandwich2(p: np.ndarray, g: np.ndarray) -> np.ndarray:
    """W = P G P for symmetric 2x2 P and G (..., 2, 2), entry by entry."""
    return sym2(
        *closed_forms.sandwich2(p[..., 0, 0], p[..., 0, 1], p[..., 1, 1], g[..., 0, 0], g[..., 0, 1], g[..., 1, 1])
    )


def position_gradient(model: MeasurementModel, lin: Linearization, w: np.ndarray) -> np.ndarray:
    """Gradient with respect to every UAV position of a J with dJ/dY = -W (Y = P^-^-1 + H^T R^-1 H).

    lin: the model's linearization at the estimate and the UAV positions (H (..., m, 2), R);
    w (..., 2, 2) symmetric. dJ = -<W, dY> = -2 <R^-1 H W, dH> + <R^-1 H W H^T R^-1, dR>, so
    dJ/dH = -2 R^-1 H W and dJ/dR = R^-1 H W H^T R^-1 (only needed where R depends on the
    geometry), and the model's vector-Jacobian product carries them to the positions.
    -> (..., N, 2). Entry by entry for the constant R (no matmul on stacks of small matrices).
    """
    h, r = lin.jac, lin.noise
    w00, w01, w11 = w[..., 0, 0, None], w[..., 0, 1, None], w[..., 1, 1, None]
    hw = np.stack(closed_forms.sym_matvec2(w00, w01, w11, h[..., 0], h[..., 1]), axis=-1)  # H W, rows (..., m)
    if r.shape[-1] == 1:
        bw = hw / r[..., 0:1, 0:1]  # R^-1 H W, (..., 1, 2)
    else:
        bw = psd_solve(np.broadcast_to(r, hw.shape[:-2] + r.shape[-2:]), hw)
    g_noise = None
    if not model.constant_noise:
        g_noise = psd_solve(
            np.broadcast_to(r, hw.shape[:-2] + r.shape[-2:]), np.swapaxes(bw @ np.swapaxes(h, -1, -2), -1, -2)
        )  # R^-1 (R^-1 H W H^T)^T
    return model.position_vjp(lin, -2.0 * bw, g_noise)
