"""Tests of foxhunt.linalg against numpy references and closed forms."""

from __future__ import annotations

import numpy as np
import pytest

from foxhunt import linalg


def random_spd(rng: np.random.Generator, batch: tuple[int, ...], n: int, scale: float = 1.0) -> np.ndarray:
    """Well-conditioned random SPD matrices (..., n, n)."""
    a = rng.standard_normal(batch + (n, n))
    return scale * (a @ np.swapaxes(a, -1, -2) + n * np.eye(n))


# --------------------------------------------------------------------------- symmetrize


def test_symmetrize_is_half_sum_with_transpose():
    rng = np.random.default_rng(1)
    a = rng.standard_normal((5, 3, 3))
    s = linalg.symmetrize(a)
    expected = np.stack([(m + m.T) / 2 for m in a])
    np.testing.assert_array_equal(s, expected)
    np.testing.assert_array_equal(s, np.swapaxes(s, -1, -2))
    assert not np.allclose(s, a)  # a was not symmetric, so something changed


def test_symmetrize_leaves_symmetric_matrix_unchanged():
    rng = np.random.default_rng(2)
    p = random_spd(rng, (4,), 2)
    p = 0.5 * (p + np.swapaxes(p, -1, -2))
    np.testing.assert_array_equal(linalg.symmetrize(p), p)


# --------------------------------------------------------------------------- psd_solve


def test_psd_solve_scalar_case_is_division():
    rng = np.random.default_rng(3)
    s = rng.uniform(0.5, 5.0, size=(6, 1, 1))
    b = rng.standard_normal((6, 1, 3))
    x = linalg.psd_solve(s, b)
    assert x.shape == (6, 1, 3)
    np.testing.assert_allclose(x, b / s, rtol=1e-15, atol=0)
    np.testing.assert_allclose(s @ x, b, rtol=1e-13, atol=1e-15)


@pytest.mark.parametrize("n", [2, 3, 4])
def test_psd_solve_matches_inverse(n):
    rng = np.random.default_rng(10 + n)
    s = random_spd(rng, (7,), n)
    b = rng.standard_normal((7, n, 2))
    x = linalg.psd_solve(s, b)
    assert x.shape == (7, n, 2)
    np.testing.assert_allclose(x, np.linalg.inv(s) @ b, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(s @ x, b, rtol=1e-10, atol=1e-12)


def test_psd_solve_single_column_batched():
    rng = np.random.default_rng(4)
    s = random_spd(rng, (3,), 2)
    b = rng.standard_normal((3, 2, 1))
    x = linalg.psd_solve(s, b)
    for m in range(3):
        np.testing.assert_allclose(x[m], np.linalg.solve(s[m], b[m]), rtol=1e-12, atol=1e-14)


# --------------------------------------------------------------------------- joseph_update


def _optimal_gain(p, h, r):
    s = h @ p @ np.swapaxes(h, -1, -2) + r
    return p @ np.swapaxes(h, -1, -2) @ np.linalg.inv(s)


@pytest.mark.parametrize("m", [1, 2])
def test_joseph_equals_standard_form_for_optimal_gain(m):
    rng = np.random.default_rng(20 + m)
    batch = 6
    p = random_spd(rng, (batch,), 2, scale=100.0)
    h = rng.standard_normal((batch, m, 2))
    r = random_spd(rng, (batch,), m, scale=3.0)
    k = _optimal_gain(p, h, r)
    joseph = linalg.joseph_update(p, k, h, r)
    standard = (np.eye(2) - k @ h) @ p
    scale = np.max(np.abs(p))
    np.testing.assert_allclose(joseph, standard, rtol=1e-10, atol=1e-12 * scale)
    # the update actually shrinks the covariance (guards against returning p)
    assert np.all(np.trace(joseph, axis1=-2, axis2=-1) < np.trace(p, axis1=-2, axis2=-1))


def test_joseph_non_optimal_gain_is_explicit_formula_and_symmetric_psd():
    rng = np.random.default_rng(30)
    batch, m = 8, 2
    p = random_spd(rng, (batch,), 2, scale=50.0)
    h = rng.standard_normal((batch, m, 2))
    r = random_spd(rng, (batch,), m)
    k = _optimal_gain(p, h, r) + 0.5 * rng.standard_normal((batch, 2, m))  # far from optimal
    out = linalg.joseph_update(p, k, h, r)
    np.testing.assert_array_equal(out, np.swapaxes(out, -1, -2))
    assert np.all(np.linalg.eigvalsh(out) > 0)
    for i in range(batch):
        a = np.eye(2) - k[i] @ h[i]
        expected = a @ p[i] @ a.T + k[i] @ r[i] @ k[i].T
        np.testing.assert_allclose(out[i], expected, rtol=1e-11, atol=1e-11 * np.abs(expected).max())
    # a non-optimal gain gives a larger covariance than the optimal one (Loewner order)
    opt = linalg.joseph_update(p, _optimal_gain(p, h, r), h, r)
    assert np.all(np.linalg.eigvalsh(out - opt) > -1e-9 * np.abs(p).max())
    assert np.all(np.trace(out - opt, axis1=-2, axis2=-1) > 0)


# --------------------------------------------------------------------------- posterior_covariance


@pytest.mark.parametrize("m", [1, 2, 3])
def test_posterior_covariance_equals_information_form(m):
    rng = np.random.default_rng(40 + m)
    batch = 5
    p = random_spd(rng, (batch,), 2, scale=1e4)
    h = rng.standard_normal((batch, m, 2))
    r = random_spd(rng, (batch,), m, scale=10.0)
    out = linalg.posterior_covariance(p, h, r)
    info = np.linalg.inv(np.linalg.inv(p) + np.swapaxes(h, -1, -2) @ np.linalg.inv(r) @ h)
    np.testing.assert_allclose(out, info, rtol=1e-8, atol=1e-10 * np.abs(p).max())
    np.testing.assert_array_equal(out, np.swapaxes(out, -1, -2))


def test_posterior_covariance_broadcasts_shared_r():
    rng = np.random.default_rng(45)
    p = random_spd(rng, (4,), 2, scale=1e3)
    h = rng.standard_normal((4, 2, 2))
    r = random_spd(rng, (), 2)
    out = linalg.posterior_covariance(p, h, r)
    for i in range(4):
        info = np.linalg.inv(np.linalg.inv(p[i]) + h[i].T @ np.linalg.inv(r) @ h[i])
        np.testing.assert_allclose(out[i], info, rtol=1e-9, atol=1e-10 * np.abs(p).max())


# --------------------------------------------------------------------------- det2 / inv2 / trace


def test_det2_and_inv2_against_numpy():
    rng = np.random.default_rng(50)
    a = rng.standard_normal((3, 4, 2, 2)) * 10.0
    np.testing.assert_allclose(linalg.det2(a), np.linalg.det(a), rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(linalg.inv2(a), np.linalg.inv(a), rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(linalg.inv2(a) @ a, np.broadcast_to(np.eye(2), a.shape), atol=1e-10)


def test_trace_against_numpy():
    rng = np.random.default_rng(51)
    a = rng.standard_normal((5, 3, 3))
    np.testing.assert_allclose(linalg.trace(a), [np.trace(x) for x in a], rtol=1e-15)


# --------------------------------------------------------------------------- eig2_max


def _check_eig2_max(a: np.ndarray, rtol: float = 1e-12):
    lam, v = linalg.eig2_max(a)
    w, vecs = np.linalg.eigh(a)
    scale = np.abs(w).max(axis=-1)
    np.testing.assert_allclose(lam, w[..., 1], rtol=rtol, atol=1e-14 * scale.max())
    np.testing.assert_allclose(np.linalg.norm(v, axis=-1), 1.0, rtol=1e-14)
    # eigenvector equation A v = lam v
    av = (a @ v[..., None])[..., 0]
    resid = np.linalg.norm(av - lam[..., None] * v, axis=-1)
    assert np.all(resid <= 1e-12 * scale)
    # v agrees (up to sign) with numpy's top eigenvector where the gap is not tiny
    gap = w[..., 1] - w[..., 0]
    ok = gap > 1e-6 * scale
    dot = np.abs(np.sum(v * vecs[..., :, 1], axis=-1))
    np.testing.assert_allclose(dot[ok], 1.0, rtol=1e-9)
    return lam, v


def test_eig2_max_random_spd():
    rng = np.random.default_rng(60)
    a = random_spd(rng, (200,), 2, scale=1e6)
    _check_eig2_max(a)


def test_eig2_max_negative_off_diagonal():
    rng = np.random.default_rng(61)
    a = random_spd(rng, (200,), 2)
    a[..., 0, 1] = -np.abs(a[..., 0, 1])
    a[..., 1, 0] = a[..., 0, 1]
    assert np.all(a[..., 0, 1] < 0)
    _check_eig2_max(a)
    # both orderings of the diagonal with q < 0
    b = np.array([[[5.0, -2.0], [-2.0, 1.0]], [[1.0, -2.0], [-2.0, 5.0]]])
    _check_eig2_max(b)


def test_eig2_max_nearly_diagonal():
    rng = np.random.default_rng(62)
    d = rng.uniform(1.0, 1e4, size=(100, 2))
    q = rng.choice([-1.0, 1.0], size=100) * 10.0 ** rng.uniform(-14, -6, size=100) * d.max(axis=-1)
    a = np.zeros((100, 2, 2))
    a[:, 0, 0], a[:, 1, 1] = d[:, 0], d[:, 1]
    a[:, 0, 1] = a[:, 1, 0] = q
    _lam, v = _check_eig2_max(a)
    # the top eigenvector is (nearly) the axis of the larger diagonal entry
    axis = np.argmax(d, axis=-1)
    np.testing.assert_allclose(np.abs(v[np.arange(100), axis]), 1.0, rtol=1e-6)
    # diagonal with q exactly 0, both orderings
    lam2, v2 = linalg.eig2_max(np.array([[[3.0, 0.0], [0.0, 1.0]], [[1.0, 0.0], [0.0, 3.0]]]))
    np.testing.assert_array_equal(lam2, [3.0, 3.0])
    np.testing.assert_array_equal(np.abs(v2), [[1.0, 0.0], [0.0, 1.0]])


def test_eig2_max_exactly_degenerate():
    a = np.array([[[2.0, 0.0], [0.0, 2.0]], [[7.5e6, 0.0], [0.0, 7.5e6]]])
    lam, v = linalg.eig2_max(a)
    np.testing.assert_array_equal(lam, [2.0, 7.5e6])
    np.testing.assert_array_equal(v, [[1.0, 0.0], [1.0, 0.0]])
    assert np.all(np.isfinite(v))


def test_eig2_max_mixed_batch_with_degenerate_entry():
    # a degenerate entry must not disturb the others in the same batch
    rng = np.random.default_rng(63)
    a = random_spd(rng, (5,), 2)
    a[2] = 4.0 * np.eye(2)
    lam, v = linalg.eig2_max(a)
    np.testing.assert_array_equal(v[2], [1.0, 0.0])
    np.testing.assert_allclose(lam, np.linalg.eigvalsh(a)[:, 1], rtol=1e-12)


# --------------------------------------------------------------------------- wrap_angle


def test_wrap_angle_range_and_equivalence():
    rng = np.random.default_rng(70)
    a = rng.uniform(-50.0, 50.0, size=10_000)
    w = linalg.wrap_angle(a)
    assert np.all(w >= -np.pi) and np.all(w < np.pi)
    # same angle: a - w is a multiple of 2 pi
    k = (a - w) / (2 * np.pi)
    np.testing.assert_allclose(k, np.round(k), atol=1e-12)
    # angles already inside the range are unchanged
    inside = rng.uniform(-3.0, 3.0, size=100)
    np.testing.assert_allclose(linalg.wrap_angle(inside), inside, atol=1e-15)


def test_wrap_angle_boundaries():
    np.testing.assert_allclose(linalg.wrap_angle(np.pi), -np.pi)
    np.testing.assert_allclose(linalg.wrap_angle(-np.pi), -np.pi)
    np.testing.assert_allclose(linalg.wrap_angle(3 * np.pi), -np.pi)
    np.testing.assert_allclose(linalg.wrap_angle(2 * np.pi), 0.0, atol=1e-15)
    np.testing.assert_allclose(linalg.wrap_angle(np.array([1.5 * np.pi, -1.5 * np.pi])), [-0.5 * np.pi, 0.5 * np.pi])


def test_wrap_angle_just_below_minus_pi_stays_in_range():
    # The float just below -pi: (a + pi) is a tiny negative number, and
    # (tiny negative) % (2 pi) rounds to exactly 2 pi, so the naive formula returns +pi,
    # outside the documented half-open range [-pi, pi).
    a = np.array([np.nextafter(-np.pi, -np.inf), np.nextafter(-3 * np.pi, -np.inf)])
    w = linalg.wrap_angle(a)
    assert np.all(w >= -np.pi) and np.all(w < np.pi), w


def test_cholesky_where_is_numpys_where_that_succeeds_and_marks_where_it_fails():
    rng = np.random.default_rng(5)
    a = rng.normal(size=(6, 2, 2))
    spd = a @ np.swapaxes(a, -1, -2) + 0.1 * np.eye(2)
    chol, ok = linalg.cholesky_where(spd)
    np.testing.assert_array_equal(chol, np.linalg.cholesky(spd))  # bit for bit
    assert ok.all()
    bad = spd.copy()
    bad[2] = [[4.0, 2.0], [2.0, 1.0]]  # rank one: a cloud on a line
    bad[4] = 0.0  # a cloud on a point
    with pytest.raises(np.linalg.LinAlgError):
        np.linalg.cholesky(bad)
    chol, ok = linalg.cholesky_where(bad)
    assert list(ok) == [True, True, False, True, False, True]
    np.testing.assert_array_equal(chol[ok], np.linalg.cholesky(spd[ok]))
    assert np.all(chol[~ok] == 0.0)


def test_cholesky2_is_numpys_factor_of_2x2_stacks():
    rng = np.random.default_rng(3)
    a = rng.normal(size=(50, 2, 2))
    p = a @ np.swapaxes(a, -1, -2) + 1e-3 * np.eye(2)
    assert np.allclose(linalg.cholesky2(p), np.linalg.cholesky(p), rtol=1e-12, atol=1e-12)
    # a singular one (a line): the second pivot is 0, not NaN
    line = np.array([[4.0, 2.0], [2.0, 1.0]])
    got = linalg.cholesky2(line)
    assert np.allclose(got @ got.T, line) and got[1, 1] == 0.0
