"""The batch MAP: the minimum over all emissions at once of the prior term plus the
normalized residuals, by multi-start damped Gauss-Newton. Against scipy.optimize.least_squares
on the same data, its covariance against finite differences, and the multimodal case: from a
20 km prior the EKF of `locate` ends on a wrong mode, confidently; the batch MAP is near the
truth and the filter's fit check warns."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from pyproj import Transformer
from scipy import optimize

from _flight import SimulatedFlight, enu_transformer, invoke, scenario_text, write_log
from foxhunt import geodesy
from foxhunt.estimators import fit, map_fit
from foxhunt.flight import flightlog
from foxhunt.models.noisy_tdoa import NoisyTdoaModel

C = 299_792_458.0
SIGMA = 1e-8


@pytest.fixture(scope="module")
def flight(tmp_path_factory):
    d = tmp_path_factory.mktemp("batch")
    # flown with the paper's EKF steering (the log's data, pinned: the filters under test run on it)
    f = SimulatedFlight(d, scenario_text(duration=300.0, extra='[estimator]\nmethod = "ekf"\n'))
    f.log = write_log(d / "log.csv", f.log_rows())
    return f


@pytest.fixture(scope="module")
def bare(flight):
    """locate's documented mode without a scenario: the first fix's lat/lon at height 0 as the origin,
    the prior N(centroid of the fixes, (20 km)^2 I), sigma_toa 1e-8 s."""
    log = flightlog.read_log(flight.log, 2)
    first = log.first_fix()
    origin = geodesy.Origin(first.latitude, first.longitude, 0.0)
    prior_mean, prior_cov = flightlog.centroid(log, origin), 20000.0**2 * np.eye(2)
    res = flightlog.locate(log, origin, prior_mean, prior_cov, SIGMA, estimator="ekf")  # the paper's EKF misses
    return log, origin, prior_mean, prior_cov, res


def whitened_residuals(x, prior_mean, prior_cov, data):
    """The residual vector whose squared norm is f(x), written out here: the prior whitened by
    the Cholesky factor of P0, each range difference by sqrt(R) = sqrt(2) c sigma (two UAVs)."""
    prior = np.linalg.solve(np.linalg.cholesky(prior_cov), x - prior_mean)
    z, s, alt = data
    r = np.sqrt(np.sum((x - s) ** 2, axis=-1) + alt**2)  # (L, 2)
    return np.concatenate([prior, (z - (r[:, 0] - r[:, 1])) / (math.sqrt(2.0) * C * SIGMA)])


def local_data(log, origin):
    """(z (L,), s (L, 2, 2), altitudes (L, 2)) of every emission, via pyproj (not foxhunt's geodesy)."""
    tr = Transformer.from_pipeline(
        "+proj=pipeline +step +proj=unitconvert +xy_in=deg +xy_out=rad +step +proj=cart +ellps=WGS84 "
        f"+step +proj=topocentric +ellps=WGS84 +lat_0={origin.latitude} +lon_0={origin.longitude} "
        f"+h_0={origin.altitude}"
    )
    z, s, alt = [], [], []
    for e in log.emissions:
        east, north, up = tr.transform(e.lon, e.lat, e.alt)
        z.append(C * (e.toa[0] - e.toa[1]))
        s.append(np.stack([east, north], axis=-1))
        alt.append(up)
    return np.array(z), np.array(s), np.array(alt)


def test_batch_map_is_the_least_squares_minimum(bare):
    log, origin, prior_mean, prior_cov, res = bare
    bmap = flightlog.locate_batch(res, prior_mean, prior_cov)
    data = local_data(log, origin)
    ls = optimize.least_squares(
        whitened_residuals,
        bmap.mean + [40.0, -30.0],
        args=(prior_mean, prior_cov, data),
        method="lm",
        xtol=1e-15,
        ftol=1e-15,
        gtol=1e-15,
    )
    assert ls.success
    np.testing.assert_allclose(bmap.mean, ls.x, rtol=0, atol=1e-6)
    assert bmap.cost == pytest.approx(2.0 * ls.cost, rel=1e-9)  # least_squares' cost is half the squared norm
    # its fit is the measurements' part of the cost, over n - 2 degrees of freedom
    prior_term = float((bmap.mean - prior_mean) @ np.linalg.solve(prior_cov, bmap.mean - prior_mean))
    assert float(bmap.fit.chi2) == pytest.approx(bmap.cost - prior_term, rel=1e-9) and bmap.fit.dof == 298


def test_batch_covariance_is_the_inverse_gauss_newton_hessian(bare):
    log, origin, prior_mean, prior_cov, res = bare
    bmap = flightlog.locate_batch(res, prior_mean, prior_cov)
    data = local_data(log, origin)
    # (P0^-1 + sum H^T R^-1 H) = J^T J of the whitened residuals' Jacobian, by central differences
    h = 1e-3
    jac = np.stack(
        [
            (
                whitened_residuals(bmap.mean + d, prior_mean, prior_cov, data)
                - whitened_residuals(bmap.mean - d, prior_mean, prior_cov, data)
            )
            / (2 * h)
            for d in h * np.eye(2)
        ],
        axis=-1,
    )
    np.testing.assert_allclose(bmap.cov, np.linalg.inv(jac.T @ jac), rtol=1e-6)

    # and the Hessian of f itself (which has the residuals' curvature too, small at the MAP):
    # f/2's Hessian by central differences, inverted, within 1 % of the covariance
    def f(x):
        return float(np.sum(whitened_residuals(x, prior_mean, prior_cov, data) ** 2))

    h = 0.05
    hess = np.empty((2, 2))
    for i, di in enumerate(h * np.eye(2)):
        for j, dj in enumerate(h * np.eye(2)):
            hess[i, j] = (
                f(bmap.mean + di + dj) - f(bmap.mean + di - dj) - f(bmap.mean - di + dj) + f(bmap.mean - di - dj)
            ) / (4 * h * h)
    got, want = bmap.cov, np.linalg.inv(hess / 2.0)
    assert np.max(np.abs(got - want)) < 1e-2 * np.max(np.abs(want))
    assert np.max(np.abs(got - np.linalg.inv(jac.T @ jac))) < np.max(np.abs(got - want))  # GN, not the full Hessian


def test_gauss_newton_needs_the_multiple_starts(bare):
    """From a start on the far side, damped Gauss-Newton stops in a local minimum whose cost is
    orders of magnitude above the MAP's: the lowest of the starts wins."""
    _, _, prior_mean, prior_cov, res = bare
    batches = res.possible.batches()
    bmap = map_fit.batch_map(prior_mean, prior_cov, batches, starts=res.mean[None])
    assert len(bmap.starts) >= 3 and np.all(bmap.costs >= bmap.cost)
    far, cost = map_fit.gauss_newton(np.array([[28840.0, -1807.0]]), prior_mean, prior_cov, batches)
    assert cost[0] > 1e4 * bmap.cost and np.linalg.norm(far[0] - bmap.mean) > 20e3
    terms = fit.normal_terms(bmap.mean, batches)  # a stationary point of f: the normal equations hold
    gradient = np.linalg.solve(prior_cov, prior_mean - bmap.mean) + terms.grad
    assert np.max(np.abs(gradient)) < 1e-6 * np.max(np.abs(terms.info))  # [1/m]: below a um of step


def _truth_in(origin: dict) -> np.ndarray:
    """The truth (6000, 8000) m of the scenario's frame, in locate's frame (`origin` of locate.json), via pyproj."""
    lon, lat, alt = enu_transformer().transform(6000.0, 8000.0, 0.0, direction="INVERSE")
    e, n, _ = Transformer.from_pipeline(
        "+proj=pipeline +step +proj=unitconvert +xy_in=deg +xy_out=rad +step +proj=cart +ellps=WGS84 "
        f"+step +proj=topocentric +ellps=WGS84 +lat_0={origin['latitude']} +lon_0={origin['longitude']} "
        f"+h_0={origin['altitude']}"
    ).transform(lon, lat, alt)
    return np.array([e, n])


def test_the_default_estimator_finds_that_mode_itself(flight, tmp_path):
    """The same log and mode with the default estimator (gsf): the filter's own estimate is where
    the batch MAP is (within 1 m), near the truth, and the data fit it: no warning."""
    code, _, err = invoke(["locate", str(flight.log), "--sigma-toa", "1e-8", "--out", str(tmp_path / "o")])
    assert code == 0 and err == ""
    res = json.loads((tmp_path / "o" / "locate.json").read_text())
    est, bm = res["estimate"], res["batch_map"]
    assert np.linalg.norm([est["x"] - bm["x"], est["y"] - bm["y"]]) < 1.0
    assert np.linalg.norm(np.array([est["x"], est["y"]]) - _truth_in(res["origin"])) < 60.0
    assert res["fit"]["p_value"] > 0.01 and res["warning"] is None


def test_locate_finds_the_mode_the_filter_missed_and_warns(flight, tmp_path):
    """The documented mode without a scenario (the first fix at height 0 as the origin, a 20 km
    prior, --sigma-toa 1e-8) with --estimator ekf: the EKF ends 22 km off with a 24 m ellipse; the batch MAP is within
    60 m of the truth (the rest is the emitter's height: it is 400 m above the assumed 0 m),
    and the fit check of the filter's estimate warns, naming the batch MAP, which fits."""
    code, out, err = invoke(
        ["locate", str(flight.log), "--sigma-toa", "1e-8", "--estimator", "ekf", "--out", str(tmp_path / "o")]
    )
    assert code == 0
    res = json.loads((tmp_path / "o" / "locate.json").read_text())
    truth = _truth_in(res["origin"])
    est, bm = res["estimate"], res["batch_map"]
    e, n = truth
    lon, lat, _ = enu_transformer().transform(6000.0, 8000.0, 0.0, direction="INVERSE")
    assert np.linalg.norm([est["x"] - e, est["y"] - n]) > 10e3 and res["ellipse95"]["semi_major"] < 100.0
    assert np.linalg.norm(np.array([bm["x"], bm["y"]]) - truth) < 60.0
    assert res["fit"]["p_value"] < 1e-100 and bm["fit"]["p_value"] > 0.01
    assert "wrong mode" in res["warning"] and "the batch MAP" in res["warning"] and "fits (p" in res["warning"]
    assert err == f"foxhunt locate: warning: {res['warning']}\n"
    lines = out.splitlines()
    assert len(lines) == 5 and lines[0].startswith("emitter at ") and lines[2].startswith("fit: chi2 = ")
    assert lines[3].startswith(f"batch MAP: {bm['lat']:.7f}, {bm['lon']:.7f} (x {bm['x']:.2f} m, y {bm['y']:.2f} m)")
    assert abs(bm["lat"] - lat) < 1e-3 and abs(bm["lon"] - lon) < 1e-3


def _synthetic_history(count: int, noisy: bool = False, seed: int = 0) -> fit.TdoaHistory:
    """`count` emissions of an emitter at (1200, -800) m, heard by two UAVs (two in three) or three
    at random places; with `noisy`, by two UAVs, with a NoisyTdoaModel (path loss, each row's own
    position_var)."""
    rng = np.random.default_rng(seed)
    model = NoisyTdoaModel(np.zeros(2), SIGMA, 0.0, C, 1000.0, 2.0, 0.0) if noisy else None
    history = fit.TdoaHistory(SIGMA, 0.0, C, model=model)
    truth = np.array([1200.0, -800.0])
    for k in range(count):
        n = 2 if k % 3 or noisy else 3
        s, alt = rng.uniform(-3000.0, 3000.0, (n, 2)), rng.uniform(300.0, 900.0, n)
        r = np.sqrt(np.sum((truth - s) ** 2, axis=-1) + alt**2)
        history.add(r[0] - r[1:] + 3.0 * rng.standard_normal(n - 1), s, alt, rng.uniform(0.0, 4.0, n))
    return history


@pytest.mark.parametrize("noisy", [False, True])
def test_chunked_sums_equal_the_whole_sums(noisy):
    """chi2 and the normal terms summed over chunks of a few rows (many chunks per batch) are the
    sums over whole batches to rounding; each chunk holds at most `chunk` entries."""
    batches = _synthetic_history(500, noisy).batches()
    x = np.random.default_rng(1).uniform(-2000.0, 2000.0, (7, 3, 2))
    whole, small = 10**9, 21 * 3 * 5  # 21 points: 5 rows of three UAVs, 7 of two per chunk
    for b in batches:
        parts = fit.chunks(b, 21, small)
        assert len(parts) > 10 and all(21 * len(p.z) * p.s.shape[1] <= small for p in parts)
        np.testing.assert_array_equal(np.concatenate([p.z for p in parts]), b.z)
    assert fit.chunks(batches[0], 21, whole) == [batches[0]]  # fits: the batch itself, summed as before
    np.testing.assert_allclose(fit.chi_square(x, batches, small), fit.chi_square(x, batches, whole), rtol=1e-12)
    got, want = fit.normal_terms(x, batches, small), fit.normal_terms(x, batches, whole)
    for g, w in zip(got, want):
        np.testing.assert_allclose(g, w, rtol=1e-12, atol=1e-12 * np.max(np.abs(w)))


def test_batch_map_memory_does_not_grow_with_the_emissions():
    """The batch MAP of 3000 emissions (its 41 x 41 start grid against all of them at once would
    take ~100 MB per temporary) peaks at a few chunks' worth of memory, the same as 600 emissions',
    and chunking changes its answer by rounding only."""
    import tracemalloc

    prior_mean, prior_cov = np.zeros(2), 3000.0**2 * np.eye(2)
    peaks, maps = [], []
    for count in (600, 3000):
        batches = _synthetic_history(count).batches()
        tracemalloc.start()
        try:
            maps.append(map_fit.batch_map(prior_mean, prior_cov, batches))
            peaks.append(tracemalloc.get_traced_memory()[1])
        finally:
            tracemalloc.stop()
    bound = 8 * 8 * fit.CHUNK  # bytes: eight float64 temporaries of CHUNK entries
    assert max(peaks) < bound and peaks[1] < 1.5 * peaks[0]
    whole = map_fit.batch_map(prior_mean, prior_cov, batches, chunk=10**12)  # the 3000 at once
    np.testing.assert_allclose(maps[1].mean, whole.mean, rtol=0, atol=1e-6)
    assert maps[1].cost == pytest.approx(whole.cost, rel=1e-12)
    np.testing.assert_allclose(maps[1].cov, whole.cov, rtol=1e-9)
