"""The fit check: chi2 of the normalized residuals of every measurement taken in so
far, at the estimate, with dof = n - 2. Against an independent per-measurement sum (mixed
emission sizes), its distribution on data from the model, and `locate` and `plan`: a wrong
sigma_toa or shifted TOAs make p tiny, which `locate` says in one stderr line and in
locate.json (exit code 0); every `plan` answer carries it."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from scipy import stats

from _flight import SimulatedFlight, invoke, scenario_text, write_log
from foxhunt.estimators import fit, map_fit
from foxhunt.models import tdoa as tdoa_fns

C = tdoa_fns.SPEED_OF_LIGHT
SIGMA = 1e-8


def straight_pass(n_uav=2, steps=50, rng=None):
    """UAV positions (K, N, 2) [m] of UAVs flying north at 40 m/s, and their altitudes (N,)."""
    start = np.array([[0.0, 0.0], [2000.0, 0.0], [-1500.0, 2500.0]])[:n_uav]
    s = start + np.arange(1, steps + 1)[:, None, None] * np.array([0.0, 40.0])
    return s, np.array([1000.0, 1000.0, 900.0])[:n_uav]


def ranges(p, s, alt, z_e=0.0):
    """Slant ranges (K, N) [m], written out here (not foxhunt's)."""
    return np.sqrt(np.sum((p - s) ** 2, axis=-1) + (alt - z_e) ** 2)


def test_chi_square_is_the_sum_over_emissions_of_any_size():
    """Three UAVs, some emissions heard by two of them (UAV 2 or UAV 1 missing): TdoaHistory's
    batches give the sum of e^T R^-1 e computed emission by emission with R's explicit inverse."""
    rng = np.random.default_rng(1)
    s, alt = straight_pass(3, 40)
    truth = np.array([6000.0, 8000.0])
    hist, want_terms, at = fit.TdoaHistory(SIGMA), [], np.array([6010.0, 7990.0])
    for k in range(40):
        heard = [[0, 1, 2], [0, 2], [1, 2]][k % 3]
        toa = ranges(truth, s[k], alt) / C + SIGMA * rng.standard_normal(3)
        t = toa[heard]
        z = C * (t[0] - t[1:])
        hist.add(z, s[k, heard], alt[heard])
        r = ranges(at, s[k, heard], alt[heard])
        e = z - (r[0] - r[1:])
        m = len(heard) - 1
        r_cov = (C * SIGMA) ** 2 * (np.eye(m) + np.ones((m, m)))
        want_terms.append(e @ np.linalg.inv(r_cov) @ e)
    batches = hist.batches()
    assert sorted(b.z.shape[-1] for b in batches) == [1, 2] and fit.measurement_count(batches) == 14 * 2 + 26
    got = fit.fit_of(at, batches)
    assert float(got.chi2) == pytest.approx(math.fsum(want_terms), rel=1e-11)
    assert got.dof == 54 - 2 and float(got.p_value) == pytest.approx(stats.chi2.sf(float(got.chi2), 52), rel=1e-12)
    # batched estimates: (2, 3, 2) -> (2, 3)
    xs = at + np.arange(12.0).reshape(2, 3, 2)
    np.testing.assert_allclose(fit.chi_square(xs, batches)[1, 2], fit.chi_square(xs[1, 2], batches), rtol=1e-13)
    # a pending measurement is in batches(pending=...) but not kept
    extra = (np.array([1.0]), s[0, :2], alt[:2])
    assert fit.measurement_count(hist.batches(pending=extra)) == 55 and fit.measurement_count(hist.batches()) == 54
    few = fit.goodness_of_fit(3.0, 2)
    assert few.dof == 0 and np.isnan(few.p_value)


def test_on_data_from_the_model_chi2_has_mean_dof_and_uniform_p_values():
    """1000 seeded data sets of 50 range differences (two UAVs flying past), each fitted by the
    batch MAP (a weak prior, 50 km wide, so its term is negligible): chi2 at the fit has mean
    dof = n - 2 = 48 (the std of the mean is sqrt(2 dof / 1000) = 0.31; tolerance 1.0, while
    dof = n would be 2 off), and the p-values pass a Kolmogorov-Smirnov test for uniformity
    (statistic below 0.043, the 5 % critical value for 1000 samples)."""
    rng = np.random.default_rng(2024)
    s, alt = straight_pass(2, 50)
    truth = np.array([6000.0, 8000.0])
    prior_mean, prior_cov = truth + [300.0, -200.0], (5e4) ** 2 * np.eye(2)
    chi2, p = [], []
    for _ in range(1000):
        toa = ranges(truth, s, alt) / C + SIGMA * rng.standard_normal((50, 2))
        z = C * (toa[:, :1] - toa[:, 1:])
        batches = [fit.Batch(z, s, tdoa_fns.TdoaModel(np.broadcast_to(alt, (50, 2)), SIGMA))]
        x, _ = map_fit.gauss_newton(truth[None], prior_mean, prior_cov, batches)
        f = fit.fit_of(x[0], batches)
        chi2.append(float(f.chi2))
        p.append(float(f.p_value))
    assert f.dof == 48
    assert abs(np.mean(chi2) - 48.0) < 1.0 and abs(np.mean(chi2) - 50.0) > 1.0, np.mean(chi2)
    assert stats.kstest(p, "uniform").statistic < 0.043
    assert np.var(chi2) == pytest.approx(2 * 48, rel=0.15)  # the std of a sample variance of chi2(48), 1000 draws: 9 %


# ------------------------------------------------------------------ locate


@pytest.fixture(scope="module")
def long_flight(tmp_path_factory):
    """300 s of the default scenario with an origin: the EKF has converged and fits."""
    return SimulatedFlight(tmp_path_factory.mktemp("fit"), scenario_text(duration=300.0))


def _locate(flight, tmp_path, name, rows, *opts):
    log = write_log(tmp_path / f"{name}.csv", rows)
    code, out, err = invoke(
        ["locate", str(log), "--scenario", str(flight.scenario), "--out", str(tmp_path / name), *opts]
    )
    return code, out, err, json.loads((tmp_path / name / "locate.json").read_text())


def test_locate_fits_clean_data_and_warns_on_a_wrong_sigma_or_shifted_toas(long_flight, tmp_path):
    rows = long_flight.log_rows()
    code, out, err, res = _locate(long_flight, tmp_path, "clean", rows)
    assert code == 0 and err == "" and res["warning"] is None
    f = res["fit"]
    assert f["dof"] == 298 and f["p_value"] > 0.01
    assert f"fit: chi2 = {f['chi2']:.4g} for 298 dof, p = {f['p_value']:.2g}\n" in out
    # independent: the residuals at the estimate, from the rows' fixes (pyproj) and TOAs
    # (the EKF's rounding aside, it is the same sum)
    assert f["chi2"] == pytest.approx(_chi2_of_rows(long_flight, rows, res["estimate"]), rel=1e-6)

    shifted = [list(r) for r in rows]
    for r in shifted:
        if r[1] == 2:
            # UAV 2's clock 100 ns late: 30 m in every range difference (30 ns, 9 m, moves the estimate by
            # 30 m and p only to 0.013: a constant offset is mostly absorbed by the position)
            r[5] += 100e-9
    for name, data, opts in (("sigma", rows, ["--sigma-toa", "3e-9"]), ("shifted", shifted, [])):
        code, out, err, res = _locate(long_flight, tmp_path, name, data, *opts)
        assert code == 0, err
        assert res["fit"]["p_value"] < 1e-6 and res["warning"] and "do not fit the model" in res["warning"]
        assert err == f"foxhunt locate: warning: {res['warning']}\n"  # one line
        assert f"fit: chi2 = {res['fit']['chi2']:.4g}" in out


def _chi2_of_rows(flight, rows, estimate):
    from _flight import enu_transformer

    tr = enu_transformer()
    total = 0.0
    for k in range(0, len(rows), 2):
        pos = [tr.transform(r[3], r[2], r[4]) for r in rows[k : k + 2]]  # (lon, lat, alt) -> (e, n, u)
        r = [math.sqrt((estimate["x"] - e) ** 2 + (estimate["y"] - n) ** 2 + u**2) for e, n, u in pos]
        z = C * (rows[k][5] - rows[k + 1][5])
        total += (z - (r[0] - r[1])) ** 2 / (2 * (C * SIGMA) ** 2)
    return total


# ------------------------------------------------------------------ plan


def test_every_plan_answer_carries_the_fit_of_the_measurements_so_far(long_flight):
    lines = []
    for k in range(41):
        uavs = [
            {
                "id": i + 1,
                "x": float(long_flight.pos[k, i, 0]),
                "y": float(long_flight.pos[k, i, 1]),
                "heading": float(long_flight.heading[k, i]),
            }
            for i in range(2)
        ]
        msg = {"t": float(k), "uavs": uavs}
        if k and k != 7:  # line 8 measures nothing
            msg["toa"] = long_flight.toa(k)
        lines.append(json.dumps(msg))
    code, out, err = invoke(["plan", str(long_flight.scenario)], stdin="\n".join(lines) + "\n")
    assert code == 0 and err == ""
    answers = [json.loads(a) for a in out.splitlines()]
    n = 0
    for k, a in enumerate(answers):
        n += k > 0 and k != 7
        f = a["fit"]
        assert f["dof"] == n - 2 and (f["p_value"] is None) == (n <= 2)
        est = np.array([a["estimate"]["x"], a["estimate"]["y"]])
        want = sum(
            (
                C * (long_flight.toa(j)[0] - long_flight.toa(j)[1])
                - (ranges(est, long_flight.pos[j, :, :2], long_flight.pos[j, :, 2]) @ [1.0, -1.0])
            )
            ** 2
            for j in range(1, k + 1)
            if j != 7
        ) / (2 * (C * SIGMA) ** 2)
        assert f["chi2"] == pytest.approx(want, rel=1e-7, abs=1e-9)
        if f["p_value"] is not None:
            assert f["p_value"] == pytest.approx(stats.chi2.sf(f["chi2"], n - 2), rel=1e-12)
