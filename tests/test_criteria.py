"""Tests of the optimal-design criteria and their analytic gradients (SPEC section 3)."""

from __future__ import annotations

import numpy as np
import pytest

from _models import tdoa_model
from foxhunt.planning import criteria

C = 299_792_458.0


# ----------------------------------------------------------------- independent helpers


def ref_h(p_hat: np.ndarray, s: np.ndarray, z_uav: np.ndarray, z_e: float) -> np.ndarray:
    """Jacobian rows (p - s1)/r1 - (p - sj)/rj with slant ranges; p_hat (2,), s (N, 2) -> (N-1, 2)."""
    d = p_hat - s
    r = np.sqrt(np.sum(d * d, axis=-1) + (z_uav - z_e) ** 2)
    u = d / r[:, None]
    return u[0] - u[1:]


def ref_r(n: int, sigma_toa: float) -> np.ndarray:
    return (C * sigma_toa) ** 2 * (np.eye(n - 1) + np.ones((n - 1, n - 1)))


def random_prior(rng: np.random.Generator, m: int, std: float) -> np.ndarray:
    """Anisotropic, correlated SPD priors (M, 2, 2) with a clear eigenvalue gap."""
    ang = rng.uniform(0.0, np.pi, size=m)
    rot = np.stack([np.stack([np.cos(ang), -np.sin(ang)], -1), np.stack([np.sin(ang), np.cos(ang)], -1)], -2)
    lam = np.stack([rng.uniform(1.0, 1.5, m), rng.uniform(0.2, 0.4, m)], -1) * std**2
    return rot @ (lam[..., :, None] * np.swapaxes(rot, -1, -2))


def scene(seed: int, m: int, n: int, sigma_toa: float = 1e-7, std: float = 500.0):
    rng = np.random.default_rng(seed)
    p_prior = random_prior(rng, m, std)
    p_hat = rng.uniform(4000.0, 8000.0, size=(m, 2))
    s = rng.uniform(-3000.0, 3000.0, size=(m, n, 2))
    z_uav = np.linspace(600.0, 1800.0, n)  # different altitudes
    z_e = 75.0
    return p_prior, p_hat, s, z_uav, z_e, ref_r(n, sigma_toa)


def finite_difference_gradient(name, p_prior, p_hat, s, z_uav, z_e, r, step):
    """Central differences of criterion_value with respect to every UAV coordinate; (M, N, 2)."""
    g = np.empty(s.shape)
    for i in range(s.shape[-2]):
        for k in range(2):
            d = np.zeros_like(s)
            d[..., i, k] = step
            plus = criteria.criterion_value(name, p_prior, p_hat, s + d, tdoa_model(z_uav, z_e, r))
            minus = criteria.criterion_value(name, p_prior, p_hat, s - d, tdoa_model(z_uav, z_e, r))
            g[..., i, k] = (plus - minus) / (2.0 * step)
    return g


def assert_gradient_matches(grad, fd):
    # Relative to the largest gradient entry of each run (D values ~1e9-1e12, A and E ~1e5, so
    # absolute tolerances are meaningless). The criteria vary on the scale of the ranges
    # (~km); with step 0.05 m the central-difference truncation error is ~(0.05/1000)^2 ~ 3e-9
    # relative and rounding (amplified by the P - P H^T S^-1 H P cancellation) ~1e-9, so
    # 1e-6 is a safe bound, while any wrong term in the chain rule (a factor 2, a sign,
    # horizontal instead of slant range in G) is off by >= 1e-2.
    scale = np.max(np.abs(grad), axis=(-2, -1), keepdims=True)
    assert np.all(scale > 0)
    rel = np.abs(grad - fd) / scale
    assert rel.max() < 1e-6, rel.max()


# ----------------------------------------------------------------- closed forms, N = 2


def test_rank_one_closed_forms_n2():
    m, sigma_toa = 6, 1e-8
    p_prior, p_hat, s, z_uav, z_e, r = scene(10, m, 2, sigma_toa=sigma_toa, std=2000.0)
    sigma2 = 2.0 * (C * sigma_toa) ** 2
    assert r[0, 0] == pytest.approx(sigma2, rel=1e-15)
    d = criteria.criterion_value("D", p_prior, p_hat, s, tdoa_model(z_uav, z_e, r))
    a = criteria.criterion_value("A", p_prior, p_hat, s, tdoa_model(z_uav, z_e, r))
    e = criteria.criterion_value("E", p_prior, p_hat, s, tdoa_model(z_uav, z_e, r))
    assert d.shape == a.shape == e.shape == (m,)
    for i in range(m):
        h = ref_h(p_hat[i], s[i], z_uav, z_e)[0]  # (2,)
        p = p_prior[i]
        php = h @ p @ h
        ph = p @ h
        det_expected = np.linalg.det(p) * sigma2 / (sigma2 + php)
        trace_expected = np.trace(p) - ph @ ph / (php + sigma2)
        p_plus = p - np.outer(ph, ph) / (php + sigma2)
        assert d[i] == pytest.approx(det_expected, rel=1e-9)
        assert a[i] == pytest.approx(trace_expected, rel=1e-11)
        assert e[i] == pytest.approx(np.linalg.eigvalsh(p_plus)[-1], rel=1e-10)
        # the measurement really reduced the uncertainty (so the closed form was exercised)
        assert d[i] < 0.5 * np.linalg.det(p)


def test_predicted_posterior_information_form_n3():
    p_prior, p_hat, s, z_uav, z_e, r = scene(11, 4, 3)
    pp = criteria.predicted_posterior(p_prior, p_hat, s, tdoa_model(z_uav, z_e, r))
    for i in range(4):
        h = ref_h(p_hat[i], s[i], z_uav, z_e)
        info = np.linalg.inv(np.linalg.inv(p_prior[i]) + h.T @ np.linalg.inv(r) @ h)
        np.testing.assert_allclose(pp[i], info, rtol=1e-8, atol=1e-10 * np.abs(p_prior[i]).max())


def test_d_optimality_ordering_n2():
    # among candidate positions, the largest H P^- H^T gives the smallest det P+
    rng = np.random.default_rng(20)
    sigma_toa = 1e-8
    p_prior = random_prior(rng, 1, 2000.0)[0]
    p_hat = np.array([6000.0, 8000.0])
    z_uav, z_e = np.array([1000.0, 1300.0]), 0.0
    r = ref_r(2, sigma_toa)
    cand = rng.uniform(-4000.0, 4000.0, size=(500, 2, 2))  # 500 candidate pairs (s1, s2)
    d = criteria.criterion_value("D", p_prior, p_hat, cand, tdoa_model(z_uav, z_e, r))  # broadcast over candidates
    assert d.shape == (500,)
    php = np.array([ref_h(p_hat, c, z_uav, z_e)[0] @ p_prior @ ref_h(p_hat, c, z_uav, z_e)[0] for c in cand])
    assert np.argmax(php) == np.argmin(d)
    # and the whole ordering: det P+ is decreasing in H P H^T
    order = np.argsort(-php)
    assert np.all(np.diff(d[order]) >= -1e-12 * d.max())
    assert d.max() > 1.5 * d.min()  # the candidates are genuinely different


# ----------------------------------------------------------------- analytic gradients


@pytest.mark.parametrize("n", [2, 3])
@pytest.mark.parametrize("name", ["D", "A", "E"])
def test_gradient_against_finite_differences(name, n):
    m = 5
    p_prior, p_hat, s, z_uav, z_e, r = scene(30 + n, m, n)
    # E is only differentiable away from coinciding eigenvalues: check the scene has a gap
    w = np.linalg.eigvalsh(criteria.predicted_posterior(p_prior, p_hat, s, tdoa_model(z_uav, z_e, r)))
    assert np.all((w[:, 1] - w[:, 0]) > 0.2 * w[:, 1])
    value, grad = criteria.criterion_gradient(name, p_prior, p_hat, s, tdoa_model(z_uav, z_e, r))
    assert value.shape == (m,) and grad.shape == (m, n, 2)
    np.testing.assert_allclose(
        value, criteria.criterion_value(name, p_prior, p_hat, s, tdoa_model(z_uav, z_e, r)), rtol=1e-13
    )
    fd = finite_difference_gradient(name, p_prior, p_hat, s, z_uav, z_e, r, step=0.05)
    assert_gradient_matches(grad, fd)


def test_gradient_batch_rows_equal_single_runs():
    p_prior, p_hat, s, z_uav, z_e, r = scene(40, 4, 3)
    _, grad = criteria.criterion_gradient("D", p_prior, p_hat, s, tdoa_model(z_uav, z_e, r))
    for i in range(4):
        _, g1 = criteria.criterion_gradient(
            "D", p_prior[i : i + 1], p_hat[i : i + 1], s[i : i + 1], tdoa_model(z_uav, z_e, r)
        )
        np.testing.assert_allclose(g1[0], grad[i], rtol=1e-12, atol=1e-12 * np.abs(grad[i]).max())


# ----------------------------------------------------------------- registry


@pytest.fixture
def logdet_criterion():
    name = "_test_logdet"
    assert name not in criteria.CRITERIA

    @criteria.register_criterion(name)
    def logdet(p):
        _sign, ld = np.linalg.slogdet(p)
        return ld, np.linalg.inv(p)  # d log det P / dP = P^-1 (symmetric P)

    try:
        yield name
    finally:
        criteria.CRITERIA.pop(name, None)


@pytest.mark.parametrize("n", [2, 3])
def test_registered_criterion_gradient(logdet_criterion, n):
    name = logdet_criterion
    p_prior, p_hat, s, z_uav, z_e, r = scene(50 + n, 4, n)
    value, grad = criteria.criterion_gradient(name, p_prior, p_hat, s, tdoa_model(z_uav, z_e, r))
    d = criteria.criterion_value("D", p_prior, p_hat, s, tdoa_model(z_uav, z_e, r))
    np.testing.assert_allclose(value, np.log(d), rtol=1e-12)
    fd = finite_difference_gradient(name, p_prior, p_hat, s, z_uav, z_e, r, step=0.05)
    assert_gradient_matches(grad, fd)
    # consistency with D: grad log det = grad det / det
    _, grad_d = criteria.criterion_gradient("D", p_prior, p_hat, s, tdoa_model(z_uav, z_e, r))
    np.testing.assert_allclose(grad, grad_d / d[:, None, None], rtol=1e-8, atol=1e-12 * np.abs(grad).max())


def test_unknown_criterion_raises_value_error():
    p_prior, p_hat, s, z_uav, z_e, r = scene(60, 2, 2)
    with pytest.raises(ValueError, match="unknown criterion 'Z'"):
        criteria.get_criterion("Z")
    with pytest.raises(ValueError, match="unknown criterion"):
        criteria.criterion_value("Z", p_prior, p_hat, s, tdoa_model(z_uav, z_e, r))
    with pytest.raises(ValueError, match="unknown criterion"):
        criteria.criterion_gradient("d", p_prior, p_hat, s, tdoa_model(z_uav, z_e, r))
