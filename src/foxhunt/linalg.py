"""Numerical primitives shared by the filter, the criteria and the metrics.

Every function works on stacks of matrices: the leading axes are batch axes
(Monte Carlo runs first), the last two are the matrix. Each formula lives here
once; the rest of the package calls these. The closed forms for 2x2 matrices
work on their entries in foxhunt.closed_forms, which the compiled loop (sim.fastloop)
shares.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from foxhunt import closed_forms


def symmetrize(a: np.ndarray) -> np.ndarray:
    """(A + A^T) / 2 over the last two axes; a (..., n, n)."""
    return 0.5 * (a + np.swapaxes(a, -1, -2))


def psd_solve(s: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Solve S X = B for symmetric positive definite S without forming S^-1.

    s (..., n, n), b (..., n, k) -> x (..., n, k). For n = 1 it is a division.
    """
    if s.shape[-1] == 1:
        return b / s
    return np.linalg.solve(s, b)


def cholesky_where(a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Lower Cholesky factors of the positive definite matrices among a (..., n, n), and which.

    -> (L (..., n, n), ok (...) bool): np.linalg.cholesky's factor (bit for bit) where ok, zeros
    where a matrix is not positive definite (singular, or indefinite by rounding: e.g. a
    particle cloud collapsed onto a line or a point). The caller decides what such a run means.
    """
    try:
        return np.linalg.cholesky(a), np.ones(a.shape[:-2], dtype=bool)
    except np.linalg.LinAlgError:
        pass
    flat = a.reshape(-1, *a.shape[-2:])
    out, ok = np.zeros_like(flat), np.ones(len(flat), dtype=bool)
    for i, m in enumerate(flat):
        try:
            out[i] = np.linalg.cholesky(m)
        except np.linalg.LinAlgError:
            ok[i] = False
    return out.reshape(a.shape), ok.reshape(a.shape[:-2])


def cholesky2(p: np.ndarray) -> np.ndarray:
    """Lower Cholesky factors of 2x2 positive semi-definite matrices (..., 2, 2), in closed form
    (l00 = sqrt a, l10 = b / l00, l11 = sqrt(max(d - l10^2, 0))); much faster than
    np.linalg.cholesky on stacks of small matrices."""
    l00 = np.sqrt(p[..., 0, 0])
    l10 = p[..., 1, 0] / l00
    out = np.zeros(p.shape)
    out[..., 0, 0], out[..., 1, 0] = l00, l10
    out[..., 1, 1] = np.sqrt(np.maximum(p[..., 1, 1] - l10 * l10, 0.0))
    return out


def sym2(xx: np.ndarray, xy: np.ndarray, yy: np.ndarray) -> np.ndarray:
    """The symmetric 2x2 matrices [[xx, xy], [xy, yy]] from their entries (...) -> (..., 2, 2)."""
    xx, xy, yy = np.broadcast_arrays(xx, xy, yy)
    out = np.empty(xx.shape + (2, 2))
    out[..., 0, 0] = xx
    out[..., 0, 1] = xy
    out[..., 1, 0] = xy
    out[..., 1, 1] = yy
    return out


def _is_rank1_2x2(p: np.ndarray, h: np.ndarray) -> bool:
    """A 2-D state and a single measurement: the closed forms below apply."""
    return p.shape[-2:] == (2, 2) and h.shape[-2:] == (1, 2)


def joseph_update(p: np.ndarray, k: np.ndarray, h: np.ndarray, r: np.ndarray) -> np.ndarray:
    """Joseph-form covariance update, symmetrized.

    P+ = (I - K H) P (I - K H)^T + K R K^T, valid for any gain K.
    p (..., n, n), k (..., n, m), h (..., m, n), r (..., m, m) -> (..., n, n).
    For n = 2, m = 1 (two UAVs) it is evaluated entry by entry in closed form
    (the same products, without general matmul), else with matmul.
    """
    if _is_rank1_2x2(p, h):
        return _joseph_update_2x1(p, k, h, r)
    return _joseph_update_matmul(p, k, h, r)


def _joseph_update_matmul(p, k, h, r):
    n = p.shape[-1]
    a = np.eye(n) - k @ h
    return symmetrize(a @ p @ np.swapaxes(a, -1, -2) + k @ r @ np.swapaxes(k, -1, -2))


def _joseph_update_2x1(p, k, h, r):
    """joseph_update for P (..., 2, 2), K (..., 2, 1), H (..., 1, 2), R (..., 1, 1): closed_forms.joseph_2x1
    on the stacks of entries."""
    return sym2(
        *closed_forms.joseph_2x1(
            p[..., 0, 0],
            p[..., 0, 1],
            p[..., 1, 1],
            k[..., 0, 0],
            k[..., 1, 0],
            h[..., 0, 0],
            h[..., 0, 1],
            r[..., 0, 0],
        )
    )


def posterior_covariance(p: np.ndarray, h: np.ndarray, r: np.ndarray) -> np.ndarray:
    """Covariance after a linear(ized) update with the optimal gain.

    P+ = P - P H^T (H P H^T + R)^-1 H P = (P^-1 + H^T R^-1 H)^-1, symmetrized.
    p (..., n, n), h (..., m, n), r (..., m, m) -> (..., n, n).
    For n = 2, m = 1: with g = P h^T and the scalar S = h g + r,
    P+ = P - g g^T / S entry by entry; else with matmul and psd_solve.
    """
    if _is_rank1_2x2(p, h):
        return _posterior_covariance_2x1(p, h, r)
    return _posterior_covariance_matmul(p, h, r)


def _posterior_covariance_matmul(p, h, r):
    hp = h @ p
    s = hp @ np.swapaxes(h, -1, -2) + r
    return symmetrize(p - np.swapaxes(hp, -1, -2) @ psd_solve(s, hp))


def _posterior_covariance_2x1(p, h, r):
    """posterior_covariance for P (..., 2, 2), H (..., 1, 2), R (..., 1, 1): closed_forms.posterior_2x1."""
    return sym2(
        *closed_forms.posterior_2x1(p[..., 0, 0], p[..., 0, 1], p[..., 1, 1], h[..., 0, 0], h[..., 0, 1], r[..., 0, 0])
    )


def det2(a: np.ndarray) -> np.ndarray:
    """Determinant of 2x2 matrices; a (..., 2, 2) -> (...)."""
    return closed_forms.det2(a[..., 0, 0], a[..., 0, 1], a[..., 1, 0], a[..., 1, 1])


def inv2(a: np.ndarray) -> np.ndarray:
    """Inverse of 2x2 matrices in closed form; a (..., 2, 2) -> (..., 2, 2)."""
    out = np.empty_like(a)
    d = det2(a)
    out[..., 0, 0] = a[..., 1, 1] / d
    out[..., 1, 1] = a[..., 0, 0] / d
    out[..., 0, 1] = -a[..., 0, 1] / d
    out[..., 1, 0] = -a[..., 1, 0] / d
    return out


def trace_inv2(a: np.ndarray) -> np.ndarray:
    """trace(A^-1) = (a00 + a11) / det A of 2x2 matrices; a (..., 2, 2) -> (...)."""
    return closed_forms.trace_inv2(a[..., 0, 0], a[..., 0, 1], a[..., 1, 0], a[..., 1, 1])


def quad_inv2(a: np.ndarray, e: np.ndarray) -> np.ndarray:
    """e^T A^-1 e for symmetric 2x2 A without forming A^-1; a (..., 2, 2), e (..., 2) -> (...).

    With A = [[p, q], [q, r]]: (r e0^2 - 2 q e0 e1 + p e1^2) / det A.
    """
    return closed_forms.quad_inv2(a[..., 0, 0], a[..., 0, 1], a[..., 1, 0], a[..., 1, 1], e[..., 0], e[..., 1])


def trace(a: np.ndarray) -> np.ndarray:
    """Trace over the last two axes; a (..., n, n) -> (...)."""
    if a.shape[-2:] == (2, 2):  # np.trace is slow on stacks of small matrices
        return a[..., 0, 0] + a[..., 1, 1]
    return np.trace(a, axis1=-2, axis2=-1)


def eig2_max(a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Largest eigenvalue and its unit eigenvector of symmetric 2x2 matrices.

    a (..., 2, 2) -> lam (...), v (..., 2). With a = [[p, q], [q, r]]:
    lam = (p + r)/2 + sqrt(((p - r)/2)^2 + q^2); the eigenvector is the
    better conditioned of (lam - r, q) and (q, lam - p). Where the two
    eigenvalues coincide every direction is an eigenvector; (1, 0) is returned.
    """
    p, q, r = a[..., 0, 0], a[..., 0, 1], a[..., 1, 1]
    lam, half = closed_forms.eig2_max_value(p, q, r)
    # For p >= r use (lam - r, q): its first entry is >= rad, so no cancellation.
    v1 = np.stack([lam - r, q], axis=-1)
    v2 = np.stack([q, lam - p], axis=-1)
    v = np.where((half >= 0)[..., None], v1, v2)
    norm = np.linalg.norm(v, axis=-1, keepdims=True)
    degenerate = norm[..., 0] == 0
    v = np.where(degenerate[..., None], np.array([1.0, 0.0]), v / np.where(norm == 0, 1.0, norm))
    return lam, v


def wrap_angle(a: npt.ArrayLike) -> np.ndarray:
    """Wrap angles [rad] to [-pi, pi).

    a - 2 pi floor((a + pi) / 2 pi), which leaves angles already in range
    bit for bit unchanged (and is several times faster than the float modulo);
    the last two lines move what rounding puts just outside the range back in.
    """
    a = np.asarray(a, dtype=float)
    w = a - _TWO_PI * np.floor((a + np.pi) * _INV_TWO_PI)
    w -= _TWO_PI * (w >= np.pi)  # w - 0.0 is w exactly
    w += _TWO_PI * (w < -np.pi)
    return w


_TWO_PI = 2.0 * np.pi
_INV_TWO_PI = 1.0 / _TWO_PI


CHI2_95_2DOF = 5.991464547107979  # chi-square 95 % quantile, 2 degrees of freedom: -2 ln(0.05)


def error_ellipse_axes(cov: np.ndarray, chi2: float = CHI2_95_2DOF) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Semi-axes and orientation of the ellipse x^T P^-1 x = chi2 (95 % by default).

    cov (..., 2, 2) [m^2] -> semi_major (...), semi_minor (...) [m] = sqrt(chi2 lambda),
    angle (...) [rad] of the major axis, counter-clockwise from +x, in [-pi/2, pi/2).
    """
    lam, v = eig2_max(cov)
    lam_min = np.maximum(trace(cov) - lam, 0.0)
    angle = np.arctan2(v[..., 1], v[..., 0])
    angle = wrap_angle(2.0 * angle) / 2.0  # an axis, not a direction
    return np.sqrt(chi2 * lam), np.sqrt(chi2 * lam_min), angle


def ellipse_points(mean: np.ndarray, cov: np.ndarray, count: int = 72, chi2: float = CHI2_95_2DOF) -> np.ndarray:
    """`count` + 1 points (the first repeated last) counter-clockwise on the ellipse of
    error_ellipse_axes around mean (..., 2); cov (..., 2, 2) -> (..., count + 1, 2) [m]."""
    a, b, angle = error_ellipse_axes(cov, chi2)
    t = np.linspace(0.0, 2.0 * np.pi, count + 1)
    t[-1] = 0.0  # close the ring exactly
    c, s = np.cos(angle)[..., None], np.sin(angle)[..., None]
    u, w = a[..., None] * np.cos(t), b[..., None] * np.sin(t)
    return np.stack([mean[..., :1] + c * u - s * w, mean[..., 1:] + s * u + c * w], axis=-1)
