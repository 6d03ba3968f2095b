"""Outside check: reproduce every number of trajectory.csv from the scenario alone.

An independent implementation of SPEC.md, written here from the SPEC and the
documented random streams (docs/explanations/maths.md), with FilterPy's
EKF as the filter, reads `foxhunt run`'s trajectory.csv and recomputes each
column. Nothing from foxhunt is used but the CLI that writes the file.
"""

from __future__ import annotations

import csv
import math

import numpy as np
import pytest
from filterpy.kalman import ExtendedKalmanFilter

from foxhunt.apps.cli import main

C = 299_792_458.0

SCENARIO = """
name = "repro"
duration = 40.0
dt = 1.0
seed = 7

[emitter]
position = [6000.0, 8000.0]
altitude = 35.0

[prior]
mean = [5000.0, 5000.0]
covariance = [[4.0e6, 5.0e5], [5.0e5, 2.5e6]]

[measurement]
sigma_toa = 1e-8

[[uav]]
position = [0.0, 0.0]
altitude = 1000.0
heading = 90.0
speed = 40.0
max_turn_rate = 6.0

[[uav]]
position = [2000.0, 0.0]
altitude = 1200.0
heading = 80.0
speed = 45.0
max_turn_rate = 8.0

[[uav]]
position = [-1500.0, 2500.0]
altitude = 900.0
heading = 10.0
speed = 35.0
max_turn_rate = 5.0

[planner]
method = "gradient"
criterion = "{criterion}"

[estimator]
method = "ekf"  # the paper's EKF, reproduced below
"""

UAV = [  # (altitude, speed, max_turn_rate deg/s) as in SCENARIO
    (1000.0, 40.0, 6.0),
    (1200.0, 45.0, 8.0),
    (900.0, 35.0, 5.0),
]
TRUTH, Z_E, SIGMA, SEED = (6000.0, 8000.0), 35.0, 1e-8, 7
P0 = np.array([[4.0e6, 5.0e5], [5.0e5, 2.5e6]])


def ranges(p, s):
    return [math.sqrt((p[0] - x) ** 2 + (p[1] - y) ** 2 + (a - Z_E) ** 2) for (x, y), (a, _, _) in zip(s, UAV)]


def hx(x, s):
    r = ranges((x[0, 0], x[1, 0]), s)
    return np.array([[r[0] - rj] for rj in r[1:]])


def jac(p, s):
    r = ranges(p, s)
    u = [((p[0] - x) / ri, (p[1] - y) / ri) for (x, y), ri in zip(s, r)]
    return np.array([[u[0][0] - uj[0], u[0][1] - uj[1]] for uj in u[1:]])


def r_matrix(n):
    return (C * SIGMA) ** 2 * (np.eye(n - 1) + np.ones((n - 1, n - 1)))


def criterion(name, p_prior, p_hat, s):
    h = jac(p_hat, s)
    post = np.linalg.inv(np.linalg.inv(p_prior) + h.T @ np.linalg.inv(r_matrix(len(s))) @ h)
    return {"D": np.linalg.det(post), "A": np.trace(post), "E": np.linalg.eigvalsh(post)[-1]}[name]


def read(path):
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    return rows


@pytest.mark.parametrize("crit", ["D", "A"])
def test_every_column_of_trajectory_csv_is_reproduced(tmp_path, crit, capsys):
    scen = tmp_path / "repro.toml"
    scen.write_text(SCENARIO.replace("{criterion}", crit))
    assert main(["run", str(scen), "--out", str(tmp_path / "out")]) == 0
    capsys.readouterr()
    rows = read(tmp_path / "out" / "trajectory.csv")
    n, K = 3, 40
    assert len(rows) == K + 1
    f = lambda row, key: float(row[key])
    pos = np.array([[[f(r, f"uav{i}_x"), f(r, f"uav{i}_y")] for i in (1, 2, 3)] for r in rows])
    hdg = np.deg2rad([[f(r, f"uav{i}_heading") for i in (1, 2, 3)] for r in rows])

    # Run 0's TOA noise, drawn as documented: SeedSequence spawning, one stream per run.
    child = np.random.SeedSequence(SEED).spawn(1)[0]
    noise = SIGMA * np.random.default_rng(child).standard_normal((K, n))

    ekf = ExtendedKalmanFilter(dim_x=2, dim_z=n - 1)
    ekf.x = np.array([[5000.0], [5000.0]])
    ekf.P = P0.copy()
    ekf.R = r_matrix(n)
    info = np.linalg.inv(P0)
    assert rows[0]["z2"] == rows[0]["criterion"] == ""
    assert [f(rows[0], c) for c in ("est_x", "est_y", "cov_xx", "cov_xy", "cov_yy")] == [
        5000.0,
        5000.0,
        4e6,
        5e5,
        2.5e6,
    ]

    for k in range(1, K + 1):
        row, prev = rows[k], rows[k - 1]
        s = pos[k]
        # Motion: constant speed along the heading, turn within the limit.
        for i, (alt, v, w) in enumerate(UAV):
            step = s[i] - pos[k - 1, i]
            assert np.hypot(*step) == pytest.approx(v, rel=1e-12)
            assert math.atan2(step[1], step[0]) == pytest.approx(math.remainder(hdg[k, i], 2 * math.pi), abs=1e-9)
            turn = abs(math.remainder(hdg[k, i] - hdg[k - 1, i], 2 * math.pi))
            assert turn <= math.radians(w) + 1e-12
            assert f(row, f"uav{i + 1}_z") == alt
        # The planner (no constraints here): -gradient of the criterion at the current
        # positions, by central differences of our own criterion, clamped to the turn arc.
        p_hat = (f(prev, "est_x"), f(prev, "est_y"))
        p_prior = np.array([[f(prev, "cov_xx"), f(prev, "cov_xy")], [f(prev, "cov_xy"), f(prev, "cov_yy")]])
        for i, (_, _, w) in enumerate(UAV):
            g = []
            for d in range(2):
                e = np.zeros((n, 2))
                e[i, d] = 1e-2
                g.append(
                    (criterion(crit, p_prior, p_hat, pos[k - 1] + e) - criterion(crit, p_prior, p_hat, pos[k - 1] - e))
                    / 2e-2
                )
            want = math.atan2(-g[1], -g[0])
            delta = max(-math.radians(w), min(math.radians(w), math.remainder(want - hdg[k - 1, i], 2 * math.pi)))
            assert math.remainder(hdg[k, i] - (hdg[k - 1, i] + delta), 2 * math.pi) == pytest.approx(0.0, abs=1e-6)
        # criterion column: the criterion at the chosen waypoints, H at the previous estimate
        assert f(row, "criterion") == pytest.approx(criterion(crit, p_prior, p_hat, s), rel=1e-9)
        # z_j = (r1 - rj) + c (n1 - nj) at the truth
        r = ranges(TRUTH, s)
        for j in range(2, n + 1):
            want_z = (r[0] - r[j - 1]) + C * (noise[k - 1, 0] - noise[k - 1, j - 1])
            assert f(row, f"z{j}") == pytest.approx(want_z, rel=0, abs=1e-9)
        # EKF update with FilterPy on the file's z
        z = np.array([[f(row, f"z{j}")] for j in range(2, n + 1)])
        ekf.update(z, lambda x, s: jac((x[0, 0], x[1, 0]), s), hx, args=(s,), hx_args=(s,))
        got = [f(row, c) for c in ("est_x", "est_y", "cov_xx", "cov_xy", "cov_yy")]
        moments = [ekf.x[0, 0], ekf.x[1, 0], ekf.P[0, 0], 0.5 * (ekf.P[0, 1] + ekf.P[1, 0]), ekf.P[1, 1]]
        np.testing.assert_allclose(got, moments, rtol=1e-9)
        # bound: J_k = P0^-1 + sum H^T R^-1 H at the truth
        h = jac(TRUTH, s)
        info = info + h.T @ np.linalg.inv(r_matrix(n)) @ h
        assert f(row, "bound") == pytest.approx(math.sqrt(np.trace(np.linalg.inv(info))), rel=1e-10)
        assert (f(row, "true_x"), f(row, "true_y")) == TRUTH
        assert row["flags"] == ""
        assert f(row, "t") == float(k) and int(row["k"]) == k
