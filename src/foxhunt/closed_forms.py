"""Closed forms on the entries of 2x2 matrices and 2-vectors, written once for numpy and numba.

A symmetric 2x2 matrix [[a, b], [b, d]] is passed as its entries a, b, d (a general one
as a00, a01, a10, a11), a 2-vector as x0, x1; results come back as tuples of entries.
The functions use only + - * / and numpy ufuncs (np.sqrt, np.hypot, np.minimum), and no
branches, so the same code runs

* on numpy arrays, elementwise over any broadcast shapes (linalg, estimators, criteria,
  motion call them with the stacks of entries of M runs), and
* on floats inside numba-compiled code: sim.fastloop registers every function in
  `FUNCTIONS` with numba.extending.register_jitable, so its kernel calls these very
  functions.

Both paths therefore evaluate the same operations in the same order, and the numpy path
stays the bit-exact reference of the compiled one. Changing a formula here changes both
(and the outputs pinned by tests/test_golden.py).

numba's on-disk cache of the fastloop kernels only watches fastloop.py, not this file,
so fastloop pins this file's SHA-256 (fastloop.CLOSED_FORMS_SHA256): while the two differ, the
kernels are compiled without the cache, and tests/test_fastloop.py fails until the pin
is updated.
"""

from __future__ import annotations

import numpy as np


def det2(a00, a01, a10, a11):
    """det A = a00 a11 - a01 a10."""
    return a00 * a11 - a01 * a10


def trace_inv2(a00, a01, a10, a11):
    """trace A^-1 = (a00 + a11) / det A."""
    return (a00 + a11) / det2(a00, a01, a10, a11)


def quad_inv2(a00, a01, a10, a11, e0, e1):
    """e^T A^-1 e = (a11 e0^2 - 2 a01 e0 e1 + a00 e1^2) / det A, for symmetric A (a01 = a10)."""
    num = a11 * e0 * e0 - 2.0 * a01 * e0 * e1 + a00 * e1 * e1
    return num / det2(a00, a01, a10, a11)


def sym_matvec2(a, b, d, x0, x1):
    """[[a, b], [b, d]] x = (a x0 + b x1, b x0 + d x1)."""
    return a * x0 + b * x1, b * x0 + d * x1


def innovation_2x1(a, b, d, h0, h1, r):
    """For P = [[a, b], [b, d]], one measurement row h = (h0, h1) and its variance r:
    g = P h^T and the innovation variance S = h g + r. -> (g0, g1, S)."""
    g0, g1 = sym_matvec2(a, b, d, h0, h1)
    return g0, g1, h0 * g0 + h1 * g1 + r


def gain_2x1(a, b, d, h0, h1, r):
    """Kalman gain K = P h^T / S of one measurement (innovation_2x1). -> (k0, k1, S)."""
    g0, g1, s = innovation_2x1(a, b, d, h0, h1, r)
    return g0 / s, g1 / s, s


def posterior_2x1(a, b, d, h0, h1, r):
    """Covariance after one measurement with the optimal gain: P+ = P - g g^T / S
    (g, S of innovation_2x1), the off-diagonal symmetrized. -> (xx, xy, yy)."""
    g0, g1, s = innovation_2x1(a, b, d, h0, h1, r)
    q0, q1 = g0 / s, g1 / s
    return a - g0 * q0, b - 0.5 * (g0 * q1 + g1 * q0), d - g1 * q1


def joseph_2x1(a, b, d, k0, k1, h0, h1, r):
    """Joseph form for any gain K = (k0, k1) of one measurement row h with variance r:
    A = I - K h = [[1 - k0 h0, -k0 h1], [-k1 h0, 1 - k1 h1]],  P+ = A P A^T + r K K^T,
    the off-diagonal the mean of (A P A^T)_01 and (A P A^T)_10. -> (xx, xy, yy)."""
    a00, a01, a10, a11 = 1.0 - k0 * h0, -k0 * h1, -k1 * h0, 1.0 - k1 * h1
    ap00, ap01 = a00 * a + a01 * b, a00 * b + a01 * d  # rows of A P
    ap10, ap11 = a10 * a + a11 * b, a10 * b + a11 * d
    rk0, rk1 = r * k0, r * k1
    xx = ap00 * a00 + ap01 * a01 + rk0 * k0
    xy = 0.5 * ((ap00 * a10 + ap01 * a11) + (ap10 * a00 + ap11 * a01)) + rk0 * k1
    yy = ap10 * a10 + ap11 * a11 + rk1 * k1
    return xx, xy, yy


def information_2x1(a00, a01, a10, a11, w, h0, h1):
    """J + w h^T h for one measurement row h = (h0, h1) of weight w = R^-1. -> (x00, x01, x10, x11)."""
    wh0 = w * h0
    return a00 + wh0 * h0, a01 + wh0 * h1, a10 + wh0 * h1, a11 + w * h1 * h1


def sandwich2(a, b, d, d00, d01, d11):
    """W = P D P for symmetric P = [[a, b], [b, d]] and D = [[d00, d01], [d01, d11]]
    (criteria: W = P+ (dJ/dP+) P+). -> (w00, w01, w11)."""
    pd00, pd01 = a * d00 + b * d01, a * d01 + b * d11  # rows of P D
    pd10, pd11 = b * d00 + d * d01, b * d01 + d * d11
    return pd00 * a + pd01 * b, pd00 * b + pd01 * d, pd10 * b + pd11 * d


def eig2_max_value(a, b, d):
    """Largest eigenvalue of [[a, b], [b, d]]: lam = (a + d)/2 + hypot((a - d)/2, b).
    -> (lam, half) with half = (a - d)/2, whose sign picks the better conditioned
    eigenvector (lam - d, b) (half >= 0) or (b, lam - a) (linalg.eig2_max)."""
    half = 0.5 * (a - d)
    return 0.5 * (a + d) + np.hypot(half, b), half


def los_projection(ux, uy, rng, cx, cy):
    """G c with G = (I - u u^T) / r, for the horizontal unit line-of-sight vector u, the slant
    range r and a 2-vector c: how u moves with the sensor (du/ds = -G; TdoaModel.position_vjp). -> (x, y)."""
    uc = ux * cx + uy * cy
    return (cx - ux * uc) / rng, (cy - uy * uc) / rng


def los_gradient(ux, uy, rng, cx, cy):
    """2 G c (los_projection), the gradient of a criterion with respect to a UAV position. -> (x, y)."""
    gx, gy = los_projection(ux, uy, rng, cx, cy)
    return 2.0 * gx, 2.0 * gy


def loiter_angles(cos_h, sin_h, sin_d, cos_d):
    """sin and cos of a = h + d and a = h - d by the angle-addition formulas, from those of the
    heading h and of the loiter half turn d (motion.loiter_sides). -> (sin_+, cos_+, sin_-, cos_-)."""
    sc, cs, cc, ss = sin_h * cos_d, cos_h * sin_d, cos_h * cos_d, sin_h * sin_d
    return sc + cs, cc - ss, sc - cs, cc + ss


def loiter_centre(px, py, sin_a, cos_a, side_radius):
    """Centre p + side rho n(a) of a loiter circle, n(a) = (-sin a, cos a), side_radius = side rho. -> (x, y)."""
    return px - side_radius * sin_a, py + side_radius * cos_a


def circle_clearance(dx, dy, clearance):
    """|(dx, dy)| - clearance: how far a point at offset (dx, dy) from a centre is outside the
    circle of radius `clearance` [m] (negative inside)."""
    return np.sqrt(dx * dx + dy * dy) - clearance


def box_clearance(cx, cy, xmin, ymin, xmax, ymax, radius):
    """Smallest distance of the point (cx, cy) to the walls of the box, minus radius [m]
    (how far a circle of that radius stays inside; negative where it crosses a wall)."""
    return np.minimum(np.minimum(cx - xmin, cy - ymin), np.minimum(xmax - cx, ymax - cy)) - radius


FUNCTIONS = (
    det2,
    trace_inv2,
    quad_inv2,
    sym_matvec2,
    innovation_2x1,
    gain_2x1,
    posterior_2x1,
    joseph_2x1,
    information_2x1,
    sandwich2,
    eig2_max_value,
    los_projection,
    los_gradient,
    loiter_angles,
    loiter_centre,
    circle_clearance,
    box_clearance,
)
