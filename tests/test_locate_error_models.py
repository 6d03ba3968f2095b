"""`foxhunt locate --scenario` honours every error model the scenario configures, as `run` does:
range-dependent TOA noise ([measurement] path_loss_exponent), UAV position errors ([[uav]]
position_std), clock offsets calibrated against a [reference] (the log's reference_toa column) and
an unknown emitter height ([prior] altitude_std: the height bank).

One simulated flight (its UAV track from `foxhunt run`); TOAs regenerated here under each error
model. Located with and without each key, the same log gives a larger covariance with the key; and
over a few seeded flights with TOAs drawn from each key's own model the located estimate is
consistent with the truth: every NEES below the 99.9 % point of chi2(2) and the sum over the flights
within chi2(2 FLIGHTS)'s central 99.8 %.
"""

from __future__ import annotations

import json
from typing import Any

import numpy as np
import pytest
from scipy import stats

from _flight import SimulatedFlight, enu_transformer, invoke, scenario_text, write_log
from foxhunt.flight import flightlog
from foxhunt.scenario import load_scenario

C = 299_792_458.0
SIGMA = 1e-8  # s, the default scenario's sigma_toa
TRUTH = np.array([6000.0, 8000.0])
FLIGHTS = 4  # seeded flights per error model for the consistency check
# The default scenario over 100 s with a prior near the truth (the EKF from the default 3 km prior is
# confidently wrong for its first minutes: test_flightlog), so that NEES measures the error models.
BASE = (
    scenario_text(duration=100.0)
    .replace("mean = [5000.0, 5000.0]", "mean = [5800.0, 8300.0]")
    .replace("std = 3000.0 ", "std = 500.0 ")
)
PATH_LOSS, REF_RANGE = 2.0, 3000.0
POSITION_STD = 15.0  # m
REF_POS, REF_ALT, CLOCK_STD = np.array([3000.0, -2000.0]), 50.0, 3e-8  # m, m, s
HEIGHT_STD = 200.0  # m
KEYS = {
    "plain": BASE,
    "path_loss": BASE.replace(
        "sigma_toa = 1e-8 ", f"path_loss_exponent = {PATH_LOSS}\nreference_range = {REF_RANGE}\nsigma_toa = 1e-8 "
    ),
    "position": BASE.replace("max_turn_rate = 6.0", f"max_turn_rate = 6.0\nposition_std = {POSITION_STD}"),
    "reference": BASE.replace("sigma_toa = 1e-8 ", f"clock_offset_std = {CLOCK_STD}\nsigma_toa = 1e-8 ")
    + f"\n[reference]\nposition = [{REF_POS[0]}, {REF_POS[1]}]\naltitude = {REF_ALT}\n",
    "height": BASE.replace("std = 500.0 ", f"std = 500.0\naltitude_std = {HEIGHT_STD}\n"),
}


@pytest.fixture(scope="module")
def flight(tmp_path_factory):
    return SimulatedFlight(tmp_path_factory.mktemp("track"), BASE)


@pytest.fixture(scope="module")
def scenarios(tmp_path_factory):
    d = tmp_path_factory.mktemp("scenarios")
    paths = {}
    for key, text in KEYS.items():
        assert key == "plain" or text != BASE, key  # the key went in
        paths[key] = d / f"{key}.toml"
        paths[key].write_text(text, encoding="utf-8")
    return paths


def log_rows(flight: SimulatedFlight, key: str, seed: int, z_e: float = 0.0) -> list[list]:
    """(time, uav, lat, lon, alt, toa, reference_toa) rows of the flight's steps 1..K with TOAs drawn
    from the error model of `key` ("plain": sigma_toa at every range, exact fixes, perfect clocks)."""
    rng = np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(7,)))
    k, n = flight.k, flight.n
    pos = flight.pos[1:]  # (K, N, 3) true positions
    d = np.hypot(TRUTH[0] - pos[..., 0], TRUTH[1] - pos[..., 1])
    r = np.sqrt(d**2 + (pos[..., 2] - z_e) ** 2)  # (K, N)
    sigma = SIGMA * (r / REF_RANGE) ** (0.5 * PATH_LOSS) if key == "path_loss" else np.full((k, n), SIGMA)
    offsets = rng.normal(0.0, CLOCK_STD, n) if key == "reference" else np.zeros(n)  # constant per flight
    toa = r / C + offsets + sigma * rng.standard_normal((k, n))
    r_ref = np.sqrt(np.hypot(REF_POS[0] - pos[..., 0], REF_POS[1] - pos[..., 1]) ** 2 + (pos[..., 2] - REF_ALT) ** 2)
    ref_toa = r_ref / C + offsets + SIGMA * rng.standard_normal((k, n))
    reported = pos.copy()
    if key == "position":  # the UAVs report where they are not
        reported[..., :2] += POSITION_STD * rng.standard_normal((k, n, 2))
    lon, lat, alt = enu_transformer().transform(
        reported[..., 0], reported[..., 1], reported[..., 2], direction="INVERSE"
    )
    return [
        [
            float(flight.rows[j + 1]["t"]),
            i + 1,
            float(lat[j, i]),
            float(lon[j, i]),
            float(alt[j, i]),
            float(toa[j, i]),
            float(ref_toa[j, i]),
        ]
        for j in range(k)
        for i in range(n)
    ]


HEADER = "time,uav,lat,lon,alt,toa,reference_toa"


def located(path, scenario) -> tuple[np.ndarray, np.ndarray]:
    """flightlog.locate of the log at `path` with the scenario's model and height prior (as cmd_locate)."""
    sc = load_scenario(scenario)
    model, height = flightlog.scenario_model(sc)
    log = flightlog.read_log(path, len(sc.uav))
    origin = sc.geodetic_origin()
    assert origin is not None
    res = flightlog.locate(
        log,
        origin,
        np.array(sc.prior.mean),
        sc.prior.matrix(),
        SIGMA,
        sc.propagation_speed,
        sc.emitter.altitude,
        sc.estimator.process_noise,
        estimator=sc.estimator.method,
        params=sc.estimator.params(),
        model=model,
        height=height,
    )
    return res.mean, res.cov


def test_each_key_widens_the_covariance_of_the_same_log(flight, scenarios, tmp_path):
    log = write_log(tmp_path / "log.csv", log_rows(flight, "plain", seed=1), HEADER)
    covs = {}
    for key, scenario in scenarios.items():
        code, _, err = invoke(["locate", str(log), "--scenario", str(scenario), "--out", str(tmp_path / key)])
        assert code == 0, (key, err)
        covs[key] = np.array(json.loads((tmp_path / key / "locate.json").read_text())["covariance"])
    plain = covs.pop("plain")
    for key, cov in covs.items():  # more noise in the model: a wider ellipse, in both axes' sum and in area
        assert np.trace(cov) > 1.5 * np.trace(plain), (key, cov, plain)
        assert np.linalg.det(cov) > 2.0 * np.linalg.det(plain), (key, cov, plain)


def test_the_located_estimate_is_consistent_under_each_error_model(flight, scenarios, tmp_path):
    bound = stats.chi2.ppf(0.999, 2)
    band = stats.chi2.ppf([0.001, 0.999], 2 * FLIGHTS)
    for key, scenario in scenarios.items():
        nees = []
        for seed in range(FLIGHTS):
            z_e = float(np.random.default_rng(seed).normal(0.0, HEIGHT_STD)) if key == "height" else 0.0
            log = write_log(tmp_path / f"{key}{seed}.csv", log_rows(flight, key, seed, z_e), HEADER)
            mean, cov = located(log, scenario)
            e = mean - TRUTH
            nees.append(float(e @ np.linalg.solve(cov, e)))
        assert max(nees) < bound and band[0] < sum(nees) < band[1], (key, nees)


def test_the_plain_model_is_overconfident_with_the_keys_data(flight, scenarios, tmp_path):
    """What the keys fix: located with the plain scenario, each key's flights' estimates are off by far
    more than their covariance says (so the consistency test has teeth)."""
    for key in ("path_loss", "position", "reference", "height"):
        nees = []
        for seed in range(FLIGHTS):
            z_e = float(np.random.default_rng(seed).normal(0.0, HEIGHT_STD)) if key == "height" else 0.0
            log = write_log(tmp_path / f"{key}{seed}.csv", log_rows(flight, key, seed, z_e), HEADER)
            mean, cov = located(log, scenarios["plain"])
            e = mean - TRUTH
            nees.append(float(e @ np.linalg.solve(cov, e)))
        assert sum(nees) > stats.chi2.ppf(0.999, 2 * FLIGHTS), (key, nees)


def test_a_calibrating_scenario_needs_the_reference_column(flight, scenarios, tmp_path):
    rows = [r[:6] for r in log_rows(flight, "reference", seed=0)]
    log = write_log(tmp_path / "log.csv", rows)
    code, out, err = invoke(
        ["locate", str(log), "--scenario", str(scenarios["reference"]), "--out", str(tmp_path / "o")]
    )
    assert code == 2 and out == "" and err.count("\n") == 1 and "reference_toa column" in err, err
    assert not (tmp_path / "o").exists()


def test_the_height_bank_is_refused_with_position_errors_as_in_run(scenarios, tmp_path):
    text = KEYS["height"].replace("max_turn_rate = 6.0", f"max_turn_rate = 6.0\nposition_std = {POSITION_STD}")
    scenario = tmp_path / "both.toml"
    scenario.write_text(text, encoding="utf-8")
    log = write_log(tmp_path / "log.csv", [[1.0, 1, 47.0, 8.0, 1400.0, 3e-5], [1.0, 2, 47.0, 8.03, 1400.0, 3e-5]])
    code_run, _, err_run = invoke(["run", str(scenario), "--out", str(tmp_path / "r")])
    code, _, err = invoke(["locate", str(log), "--scenario", str(scenario), "--out", str(tmp_path / "o")])
    why = "prior.altitude_std: an unknown emitter height is not supported together with [[uav]] position errors"
    assert code == code_run == 2 and why in err and why in err_run, (err, err_run)


def test_a_bad_reference_toa_cell_names_its_line(tmp_path):
    rows: list[list[Any]] = [[1.0, 1, 47.0, 8.0, 1400.0, 3e-5, 2e-5], [1.0, 2, 47.0, 8.03, 1400.0, 3.1e-5, ""]]
    log = write_log(tmp_path / "log.csv", rows, HEADER)
    with pytest.raises(flightlog.LogError, match=r"line 3: missing reference_toa"):
        flightlog.read_log(log, 2)
    good = flightlog.read_log(write_log(tmp_path / "ok.csv", [rows[0], rows[0][:1] + [2] + rows[0][2:]], HEADER), 2)
    ref_toa = good.emissions[0].reference_toa
    assert good.has_reference and ref_toa is not None and ref_toa.tolist() == [2e-5, 2e-5]


def test_a_modelled_gnss_bias_is_refused_by_locate_and_pf_but_run_takes_it(tmp_path):
    """locate carries no GNSS bias states (the UAVs heard change per emission): one line naming the key, exit 2,
    nothing written; `run` estimates the bias; the particle filter, which has no bias states, refuses it."""
    bias = "max_turn_rate = 6.0\nposition_bias_std = 5.0\nposition_bias_tau = 60.0"
    scenario = tmp_path / "bias.toml"
    scenario.write_text(BASE.replace("max_turn_rate = 6.0", bias).replace("duration = ", "duration = 5.0 #"), "utf-8")
    log = write_log(tmp_path / "log.csv", [[1.0, 1, 47.0, 8.0, 1400.0, 3e-5], [1.0, 2, 47.0, 8.03, 1400.0, 3e-5]])
    code, _, err = invoke(["locate", str(log), "--scenario", str(scenario), "--out", str(tmp_path / "o")])
    assert code == 2 and err.strip().endswith(
        "uav.position_bias_std: locate does not carry GNSS bias states (the UAVs heard change from one "
        "measurement to the next); set it to 0 or [estimator] model_position_errors = false"
    ), err
    assert len(err.strip().splitlines()) == 1 and not (tmp_path / "o").exists()
    assert invoke(["run", str(scenario), "--out", str(tmp_path / "r")])[0] == 0
    pf = tmp_path / "pf.toml"
    pf.write_text(scenario.read_text("utf-8") + '\n[estimator]\nmethod = "pf"\n', "utf-8")
    code, _, err = invoke(["run", str(pf), "--out", str(tmp_path / "p")])
    assert code == 2 and "estimator.method: 'pf' does not estimate a GNSS bias" in err and "Traceback" not in err
