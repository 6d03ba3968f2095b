"""Tests of foxhunt.motion: kinematics, constraint margins, steering (SPEC section 4).

Closed forms for the primitives, a dense brute-force scan of the turn arc for
`steer`, and closed-loop runs for the "never led into a corner" promise of the
turn-circle feasibility rule (module docstring of foxhunt.motion).
"""

from __future__ import annotations

import numpy as np
import pytest

from foxhunt import scenario, sim
from foxhunt.linalg import wrap_angle
from foxhunt.planning import motion
from foxhunt.scenario_to_problem import problem_from_scenario

V, OMEGA_DEG, DT = 40.0, 6.0, 1.0  # the default UAV: R = v / omega ~ 382 m, arc +-6 deg
BRUTE = 20001  # headings of the brute-force scan of a turn arc


def fleet(n: int = 2, speed: float = V, omega_deg: float = OMEGA_DEG, dt: float = DT) -> motion.Fleet:
    return motion.Fleet(
        speed=np.full(n, speed),
        max_turn_rate=np.deg2rad(np.full(n, omega_deg)),
        altitude=np.full(n, 1000.0),
        dt=dt,
    )


def unit(a):
    a = np.asarray(a, dtype=float)
    return np.stack([np.cos(a), np.sin(a)], axis=-1)


def normal(a):
    """Left normal of heading a."""
    a = np.asarray(a, dtype=float)
    return np.stack([-np.sin(a), np.cos(a)], axis=-1)


# --------------------------------------------------------------------------- advance


def test_advance_moves_v_t_along_heading():
    rng = np.random.default_rng(0)
    s = rng.uniform(-1e4, 1e4, (7, 3, 2))
    psi = rng.uniform(-np.pi, np.pi, (7, 3))
    step = np.array([40.0, 25.0, 60.0])  # per UAV, broadcast over runs
    out = motion.advance(s, psi, step)
    d = out - s
    np.testing.assert_allclose(np.linalg.norm(d, axis=-1), np.broadcast_to(step, psi.shape), rtol=1e-9)
    np.testing.assert_allclose(wrap_angle(np.arctan2(d[..., 1], d[..., 0]) - psi), 0.0, atol=1e-9)
    # exact components for a few headings
    out = motion.advance(np.zeros((1, 4, 2)), np.array([[0.0, np.pi / 2, np.pi, -np.pi / 2]]), np.full(4, 10.0))
    np.testing.assert_allclose(out[0], [[10, 0], [0, 10], [-10, 0], [0, -10]], atol=1e-12)


# --------------------------------------------------------------------------- clamp_heading


def test_clamp_heading_closed_forms_with_wrap_around():
    d = np.deg2rad
    max_turn = d(5.0)
    cases = [  # (current, desired, expected), degrees
        (0.0, 3.0, 3.0),  # inside the arc: unchanged
        (0.0, 30.0, 5.0),  # left edge
        (0.0, -30.0, -5.0),  # right edge
        (179.0, -179.0, -179.0),  # 2 deg to the left across +-180: reachable
        (179.0, -170.0, -176.0),  # 11 deg to the left across +-180: clamped to 184 = -176
        (-178.0, 170.0, 177.0),  # 12 deg to the right across +-180: -183 = 177
        (90.0, -80.0, 85.0),  # 190 deg left is 170 deg right: right edge
    ]
    cur, des, exp = (d(np.array(x)) for x in zip(*cases))
    out = motion.clamp_heading(des, cur, max_turn)
    np.testing.assert_allclose(wrap_angle(out - exp), 0.0, atol=1e-12)
    assert np.all((out >= -np.pi) & (out < np.pi))


def test_clamp_heading_respects_turn_limit_and_is_nearest():
    rng = np.random.default_rng(1)
    cur = rng.uniform(-np.pi, np.pi, 5000)
    des = rng.uniform(-np.pi, np.pi, 5000)
    max_turn = rng.uniform(0.01, 0.5, 5000)
    out = motion.clamp_heading(des, cur, max_turn)
    turn = wrap_angle(out - cur)
    assert np.all(np.abs(turn) <= max_turn + 1e-12)
    want = wrap_angle(des - cur)
    inside = np.abs(want) <= max_turn
    np.testing.assert_allclose(wrap_angle(out - des)[inside], 0.0, atol=1e-12)
    # outside the arc: the edge on the side of the shorter way round
    np.testing.assert_allclose(turn[~inside], np.sign(want[~inside]) * max_turn[~inside], atol=1e-12)


# --------------------------------------------------------------------------- zone_margin


R_TURN = 100.0  # turn radius used in the closed forms


def rotated_case(theta: float, pos, *points):
    """Rotate a configuration given at heading 0 about the origin by theta, then shift by pos."""
    c, s = np.cos(theta), np.sin(theta)
    rot = np.array([[c, -s], [s, c]])
    return (np.asarray(pos) + rot @ np.asarray(p, dtype=float) for p in points)


@pytest.mark.parametrize("theta", [0.0, 0.7, 2.5, -2.0])
def test_zone_margin_no_fly_closed_forms(theta):
    pos = np.array([1234.0, -567.0])
    psi = theta
    # A no-fly circle straight ahead at distance a, radius rho < a: the waypoint itself is clear,
    # but both turn circles (centres at distance R to each side) cross it when
    # sqrt(a^2 + R^2) < rho + R.
    a, rho = 100.0, 60.0
    (center,) = rotated_case(theta, pos, [a, 0.0])
    cons = motion.Constraints(no_fly_centers=center[None], no_fly_radii=np.array([rho]))
    assert np.linalg.norm(pos - center) > rho  # the waypoint is clear
    m = motion.zone_margin(pos, np.array(psi), R_TURN, np.zeros(2), cons)
    np.testing.assert_allclose(m, np.hypot(a, R_TURN) - rho - R_TURN, rtol=1e-12)
    assert m < 0  # infeasible

    # A no-fly circle on the left at distance 250, radius 100: the left (inner) circle crosses it
    # (margin 150 - 100 - 100 = -50), the right (outer) one is clear (350 - 100 - 100 = 150).
    (center,) = rotated_case(theta, pos, [0.0, 250.0])
    cons = motion.Constraints(no_fly_centers=center[None], no_fly_radii=np.array([100.0]))
    m = motion.zone_margin(pos, np.array(psi), R_TURN, np.zeros(2), cons)
    np.testing.assert_allclose(m, 150.0, rtol=1e-12)
    # the same on the right
    (center,) = rotated_case(theta, pos, [0.0, -250.0])
    cons = motion.Constraints(no_fly_centers=center[None], no_fly_radii=np.array([100.0]))
    np.testing.assert_allclose(motion.zone_margin(pos, np.array(psi), R_TURN, np.zeros(2), cons), 150.0, rtol=1e-12)

    # Two no-fly circles, one on each side: the better circle is limited by the nearer zone.
    c_left, c_right = rotated_case(theta, pos, [0.0, 250.0], [0.0, -300.0])
    cons = motion.Constraints(no_fly_centers=np.stack([c_left, c_right]), no_fly_radii=np.array([100.0, 100.0]))
    # left circle: min(150 - 200, 400 - 200) = -50; right circle: min(350 - 200, 200 - 200) = 0
    np.testing.assert_allclose(motion.zone_margin(pos, np.array(psi), R_TURN, np.zeros(2), cons), 0.0, atol=1e-9)


@pytest.mark.parametrize("theta", [0.0, 0.9, -2.4])
def test_zone_margin_standoff_closed_forms(theta):
    pos = np.array([-300.0, 800.0])
    # estimate straight ahead: same closed form as the no-fly circle, with rho = standoff
    (est,) = rotated_case(theta, pos, [100.0, 0.0])
    cons = motion.Constraints(standoff=60.0)
    m = motion.zone_margin(pos, np.array(theta), R_TURN, est, cons)
    np.testing.assert_allclose(m, np.hypot(100.0, R_TURN) - 160.0, rtol=1e-12)
    assert m < 0 and np.linalg.norm(pos - est) > 60.0
    # estimate to the left: the outer (right) circle is clear
    (est,) = rotated_case(theta, pos, [0.0, 250.0])
    cons = motion.Constraints(standoff=100.0)
    np.testing.assert_allclose(motion.zone_margin(pos, np.array(theta), R_TURN, est, cons), 150.0, rtol=1e-12)


def test_zone_margin_area_closed_forms():
    pos = np.array([0.0, 0.0])
    heading = np.array(0.0)  # east; left circle centre (0, 100), right (0, -100)
    # waypoint inside, 150 m above the bottom edge: the right circle crosses the edge, the
    # left one is clear: min(100 + 150, 1000 - 100, 1000 - 0, 1000 - 100) - 100 = 150.
    cons = motion.Constraints(area=np.array([[-1000.0, -150.0], [1000.0, 1000.0]]))
    np.testing.assert_allclose(motion.zone_margin(pos, heading, R_TURN, np.zeros(2), cons), 150.0, rtol=1e-12)
    # a corridor 300 m wide: the waypoint is inside, both circles (diameter 200 m) poke out by 50 m
    cons = motion.Constraints(area=np.array([[-1000.0, -150.0], [1000.0, 150.0]]))
    np.testing.assert_allclose(motion.zone_margin(pos, heading, R_TURN, np.zeros(2), cons), -50.0, rtol=1e-12)
    # heading north in the same corridor: the circles are at x = -+100, so the y-extent is 100 < 150
    np.testing.assert_allclose(
        motion.zone_margin(pos, np.array(np.pi / 2), R_TURN, np.zeros(2), cons), 50.0, rtol=1e-12
    )
    # the x edges: heading north at 150 m from the east edge: right circle centre (100, 0)
    cons = motion.Constraints(area=np.array([[-1000.0, -1000.0], [150.0, 1000.0]]))
    # right circle: 150 - 100 - 100 = -50; left circle centre (-100, 0): min(900, 250, 1000, 1000) - 100 = 150
    np.testing.assert_allclose(
        motion.zone_margin(pos, np.array(np.pi / 2), R_TURN, np.zeros(2), cons), 150.0, rtol=1e-12
    )


def test_zone_margin_combines_constraints_per_circle_and_batches():
    # The same circle must satisfy every zone: a no-fly circle kills the left circle,
    # the area edge kills the right one, so the waypoint is infeasible although each
    # constraint alone would leave one circle clear.
    pos = np.array([0.0, 0.0])
    heading = np.array(0.0)
    nofly = motion.Constraints(no_fly_centers=np.array([[0.0, 250.0]]), no_fly_radii=np.array([100.0]))
    area = motion.Constraints(area=np.array([[-1000.0, -150.0], [1000.0, 1000.0]]))
    both = motion.Constraints(
        no_fly_centers=np.array([[0.0, 250.0]]),
        no_fly_radii=np.array([100.0]),
        area=np.array([[-1000.0, -150.0], [1000.0, 1000.0]]),
    )
    assert motion.zone_margin(pos, heading, R_TURN, np.zeros(2), nofly) > 0
    assert motion.zone_margin(pos, heading, R_TURN, np.zeros(2), area) > 0
    # left: min(-50, 150) = -50; right: min(150, -50) = -50
    np.testing.assert_allclose(motion.zone_margin(pos, heading, R_TURN, np.zeros(2), both), -50.0, rtol=1e-12)

    # batched shapes (M, G) and broadcasting of the estimate
    rng = np.random.default_rng(2)
    p = rng.uniform(-500, 500, (3, 4, 2))
    h = rng.uniform(-np.pi, np.pi, (3, 4))
    est = rng.uniform(-500, 500, (3, 1, 2))
    cons = motion.Constraints(
        standoff=80.0,
        no_fly_centers=np.array([[50.0, 50.0], [-300.0, 0.0]]),
        no_fly_radii=np.array([70.0, 40.0]),
        area=np.array([[-900.0, -900.0], [900.0, 900.0]]),
    )
    m = motion.zone_margin(p, h, R_TURN, est, cons)
    assert m.shape == (3, 4)
    for a in range(3):
        for b in range(4):
            best = -np.inf
            for side in (1.0, -1.0):
                c = p[a, b] + side * R_TURN * normal(h[a, b])
                mm = min(
                    np.linalg.norm(c - est[a, 0]) - 80.0 - R_TURN,
                    np.linalg.norm(c - [50.0, 50.0]) - 70.0 - R_TURN,
                    np.linalg.norm(c - [-300.0, 0.0]) - 40.0 - R_TURN,
                    c[0] + 900 - R_TURN,
                    c[1] + 900 - R_TURN,
                    900 - c[0] - R_TURN,
                    900 - c[1] - R_TURN,
                )
                best = max(best, mm)
            np.testing.assert_allclose(m[a, b], best, rtol=1e-12, atol=1e-9)


def test_zone_margin_without_zones_is_inf():
    m = motion.zone_margin(
        np.zeros((2, 3, 2)), np.zeros((2, 3)), R_TURN, np.zeros((2, 1, 2)), motion.Constraints(min_separation=10.0)
    )
    assert m.shape == (2, 3) and np.all(np.isposinf(m))


# --------------------------------------------------------------------------- pair_margin


def test_pair_margin_min_and_max_separation():
    pos = np.array([0.0, 0.0])
    others = np.array([[500.0, 0.0], [0.0, 1500.0]])  # distances 500 and 1500
    assert motion.pair_margin(pos, others, motion.Constraints(min_separation=300.0)) == pytest.approx(200.0)
    assert motion.pair_margin(pos, others, motion.Constraints(max_separation=2000.0)) == pytest.approx(500.0)
    both = motion.Constraints(min_separation=300.0, max_separation=1600.0)
    assert motion.pair_margin(pos, others, both) == pytest.approx(100.0)  # min(200, 1100, 1200, 100)
    assert motion.pair_margin(pos, others, motion.Constraints(min_separation=600.0)) == pytest.approx(-100.0)
    assert motion.pair_margin(pos, others, motion.Constraints(max_separation=1400.0)) == pytest.approx(-100.0)
    # batched: pos (M, G, 2), others (M, 1, J, 2) as used by waypoint_margin
    rng = np.random.default_rng(3)
    p = rng.uniform(-1000, 1000, (4, 5, 2))
    o = rng.uniform(-1000, 1000, (4, 1, 3, 2))
    m = motion.pair_margin(p, o, both)
    d = np.linalg.norm(p[:, :, None, :] - o, axis=-1)
    np.testing.assert_allclose(m, np.min(np.minimum(d - 300.0, 1600.0 - d), axis=-1), rtol=1e-12)
    # off, or no other UAV: +inf
    assert np.isposinf(motion.pair_margin(pos, others, motion.Constraints(standoff=5.0)))
    assert np.isposinf(motion.pair_margin(pos, np.zeros((0, 2)), both))


# --------------------------------------------------------------------------- steer


def test_steer_unconstrained_is_clamp():
    rng = np.random.default_rng(4)
    f = fleet(3)
    desired = rng.uniform(-np.pi, np.pi, (50, 3))
    heading = rng.uniform(-np.pi, np.pi, (50, 3))
    s = rng.uniform(-1e3, 1e3, (50, 3, 2))
    out, bad = motion.steer(desired, heading, s, np.zeros((50, 2)), f, motion.Constraints())
    np.testing.assert_array_equal(out, motion.clamp_heading(desired, heading, f.max_turn))
    assert not bad.any()


def arc_scan(s_i, current, i, others, est, f, cons, n=BRUTE):
    """Dense brute force of UAV i's arc: offsets (n,), headings (B, n), margins (B, n)."""
    offsets = np.linspace(-f.max_turn[i], f.max_turn[i], n)
    grid = current[:, None] + offsets
    return offsets, grid, motion.waypoint_margin(s_i, grid, i, others, est, f, cons)


def check_steer_against_brute_force(f, cons, desired, heading, s, est):
    """Compare motion.steer with a dense scan of every UAV's arc, UAV by UAV in the documented
    order (separations against the chosen waypoints of UAVs before i and the clamped desired
    waypoints of those after i). Returns how often each outcome occurred."""
    out, flagged = motion.steer(desired, heading, s, est, f, cons)
    clamped = motion.clamp_heading(desired, heading, f.max_turn)
    chosen = motion.advance(s, out, f.step_length)
    planned = motion.advance(s, clamped, f.step_length)
    step_bf = 2 * f.max_turn / (BRUTE - 1)
    step_pkg = 2 * f.max_turn / (motion.ARC_GRID - 1)
    lipschitz = f.step_length + f.turn_radius  # |d margin / d heading| <= v T + R [m/rad]
    counts = {"clamped": 0, "nearest": 0, "none": 0}
    none_any = np.zeros(len(s), dtype=bool)
    for i in range(f.n):
        assert np.all(np.abs(wrap_angle(out[:, i] - heading[:, i])) <= f.max_turn[i] + 1e-12)
        others = np.concatenate([chosen[:, :i], planned[:, i + 1 :]], axis=1)
        m_clamped = motion.waypoint_margin(s[:, i], clamped[:, i : i + 1], i, others, est, f, cons)[:, 0]
        m_out = motion.waypoint_margin(s[:, i], out[:, i : i + 1], i, others, est, f, cons)[:, 0]
        ok = m_clamped >= 0.0
        counts["clamped"] += int(ok.sum())
        np.testing.assert_array_equal(out[ok, i], clamped[ok, i])
        rows = np.flatnonzero(~ok)
        offsets, _, margins = arc_scan(s[rows, i], heading[rows, i], i, others[rows], est[rows], f, cons)
        target = wrap_angle(clamped[rows, i] - heading[rows, i])  # offset of the clamped heading on the arc
        got = wrap_angle(out[rows, i] - heading[rows, i])
        for r, b in enumerate(rows):
            feasible = margins[r] >= 0.0
            if feasible.any():
                counts["nearest"] += 1
                # feasible within 1e-6 m, and as near to the target as the brute force finds
                assert m_out[b] >= -1e-6, (b, i, m_out[b])
                d_bf = np.min(np.abs(offsets[feasible] - target[r]))
                d_pkg = abs(got[r] - target[r])
                assert abs(d_pkg - d_bf) <= step_bf[i] + 1e-9, (b, i, d_pkg, d_bf)
            else:
                counts["none"] += 1
                none_any[b] = True
                j = np.argmax(margins[r])
                # the least-bad heading: its margin is the brute-force maximum up to the
                # package's own grid resolution, and its heading is next to the maximiser
                assert m_out[b] >= margins[r, j] - lipschitz[i] * step_pkg[i] / 2 - 1e-9, (b, i)
                assert m_out[b] <= margins[r, j] + lipschitz[i] * step_bf[i]
                assert abs(got[r] - offsets[j]) <= step_pkg[i] + step_bf[i], (b, i)
    # The flag describes the final waypoints of all UAVs together.
    final_bad = np.zeros(len(s), dtype=bool)
    for i in range(f.n):
        others = np.delete(chosen, i, axis=1)
        final_bad |= (
            motion.waypoint_margin(s[:, i], out[:, i : i + 1], i, others, est, f, cons)[:, 0] < -motion.FEASIBILITY_TOL
        )
    np.testing.assert_array_equal(flagged, final_bad)
    if not cons.has_pairs:  # without separations each UAV is alone: flagged iff its arc has nothing feasible
        np.testing.assert_array_equal(flagged, none_any)
    return counts


def random_steer_cases(rng, m):
    """UAV states close to the static zones and the standoff circle. Candidates are drawn at
    random and then picked so that each UAV's arc is, in about a third of the runs each, all
    feasible, partly feasible, or all infeasible (coarse scan), so every branch of steer runs."""
    cons = motion.Constraints(
        standoff=300.0,
        no_fly_centers=np.array([[0.0, 0.0]]),
        no_fly_radii=np.array([600.0]),
        area=np.array([[-2500.0, -2500.0], [2500.0, 2500.0]]),
    )
    f = fleet(2)
    big = 20 * m
    ang = rng.uniform(-np.pi, np.pi, (big, 2))
    dist = rng.uniform(650.0, 1500.0, (big, 2))
    s = np.stack([dist * np.cos(ang), dist * np.sin(ang)], axis=-1)
    # UAV 2 near the east edge of the area in half of the candidates
    half = big // 2
    s[:half, 1] = np.stack([rng.uniform(1500.0, 2450.0, half), rng.uniform(-2000.0, 2000.0, half)], axis=-1)
    heading = rng.uniform(-np.pi, np.pi, (big, 2))
    desired = heading + rng.uniform(-0.4, 0.4, (big, 2))
    est = rng.uniform(-2200.0, 2200.0, (big, 2))
    kind = np.zeros((big, 2), dtype=int)
    for i in range(2):
        _, _, mg = arc_scan(s[:, i], heading[:, i], i, np.zeros((big, 0, 2)), est, f, cons, n=41)
        kind[:, i] = np.where(np.all(mg >= 0, axis=1), 0, np.where(np.any(mg >= 0, axis=1), 1, 2))
    picked = np.concatenate(
        [np.flatnonzero((kind[:, 0] == k) & (kind[:, 1] == (k + 1) % 3))[: m // 3] for k in range(3)]
    )
    return f, cons, desired[picked], heading[picked], s[picked], est[picked]


def test_steer_nearest_feasible_and_least_bad_against_brute_force():
    rng = np.random.default_rng(5)
    counts = check_steer_against_brute_force(*random_steer_cases(rng, 150))
    assert min(counts.values()) >= 10, counts  # every branch was exercised


def separation_cases():
    rng = np.random.default_rng(6)
    big = 1500
    f = fleet(3)
    cons = motion.Constraints(standoff=500.0, min_separation=300.0, max_separation=1200.0)
    axis = unit(rng.uniform(-np.pi, np.pi, big))
    s1 = rng.uniform(-100, 100, (big, 2))
    s2 = s1 + rng.uniform(280.0, 330.0, (big, 1)) * axis
    s3 = s1 - rng.uniform(850.0, 900.0, (big, 1)) * axis
    s = np.stack([s1, s2, s3], axis=1)
    heading = rng.uniform(-np.pi, np.pi, (big, 3))
    desired = heading + rng.uniform(-0.3, 0.3, (big, 3))
    est = s1 + rng.uniform(1000.0, 1500.0, (big, 1)) * unit(rng.uniform(-np.pi, np.pi, big))
    return f, cons, desired, heading, s, est


def test_steer_with_separations_against_brute_force(monkeypatch):
    # Three UAVs on a line, UAV 2 near min_separation from UAV 1 and near max_separation from
    # UAV 3, a standoff circle nearby: in the first sweep UAV i is steered against the chosen
    # waypoints of the UAVs before it. Runs are picked from a larger random set so that all
    # outcomes occur. One sweep only here, so the brute force can follow it UAV by UAV.
    monkeypatch.setattr(motion, "SWEEPS", 1)
    f, cons, desired, heading, s, est = separation_cases()
    out, flagged = motion.steer(desired, heading, s, est, f, cons)
    moved = np.any(out != motion.clamp_heading(desired, heading, f.max_turn), axis=1) & ~flagged
    picked = np.concatenate(
        [np.flatnonzero(moved)[:40], np.flatnonzero(flagged)[:30], np.flatnonzero(~moved & ~flagged)[:30]]
    )
    args = (desired[picked], heading[picked], s[picked], est[picked])
    counts = check_steer_against_brute_force(f, cons, *args)
    assert min(counts.values()) >= 10, counts
    out, flagged = motion.steer(*args, f, cons)
    nxt = motion.advance(s[picked], out, f.step_length)
    ok = ~flagged
    for a, b in [(0, 1), (0, 2), (1, 2)]:
        sep = np.linalg.norm(nxt[ok, a] - nxt[ok, b], axis=-1)
        assert np.all(sep >= 300.0 - 1e-6) and np.all(sep <= 1200.0 + 1e-6)


def test_further_sweeps_keep_separations_one_uav_cannot_keep_alone(monkeypatch):
    # A separation that UAV 1 cannot restore within its arc is restored by UAV 2 in the next
    # sweep: the default sweeps flag strictly fewer runs than a single sweep, never flag a run
    # whose final waypoints are all feasible, and keep every separation where unflagged.
    f, cons, desired, heading, s, est = separation_cases()
    out, flagged = motion.steer(desired, heading, s, est, f, cons)
    monkeypatch.setattr(motion, "SWEEPS", 1)
    _, flagged_one = motion.steer(desired, heading, s, est, f, cons)
    assert flagged.sum() < flagged_one.sum()
    nxt = motion.advance(s, out, f.step_length)
    final_bad = np.zeros(len(s), dtype=bool)
    for i in range(3):
        m = motion.waypoint_margin(s[:, i], out[:, i : i + 1], i, np.delete(nxt, i, axis=1), est, f, cons)[:, 0]
        final_bad |= m < -motion.FEASIBILITY_TOL
    np.testing.assert_array_equal(flagged, final_bad)
    for a, b in [(0, 1), (0, 2), (1, 2)]:
        sep = np.linalg.norm(nxt[~flagged, a] - nxt[~flagged, b], axis=-1)
        assert np.all(sep >= 300.0 - 1e-6) and np.all(sep <= 1200.0 + 1e-6)


def test_steer_least_bad_in_a_narrow_corridor():
    # A corridor narrower than a turn circle: nothing is feasible; the best heading is the
    # one that points the better turn circle most nearly along the corridor.
    f = fleet(2)
    cons = motion.Constraints(area=np.array([[-1e5, -300.0], [1e5, 300.0]]))
    heading = np.deg2rad(np.array([[10.0, -3.0], [-7.0, 2.0]]))
    s = np.array([[[0.0, 40.0], [0.0, -100.0]], [[5000.0, 0.0], [5000.0, 120.0]]])
    desired = heading + np.deg2rad(40.0)  # clamped to the left edge of the arc
    out, flagged = motion.steer(desired, heading, s, np.zeros((2, 2)), f, cons)
    assert flagged.all()
    step_pkg = 2 * f.max_turn[0] / (motion.ARC_GRID - 1)
    for i in range(2):
        offsets, _grid, margins = arc_scan(s[:, i], heading[:, i], i, np.zeros((2, 0, 2)), np.zeros((2, 2)), f, cons)
        assert np.all(margins < 0)
        best = offsets[np.argmax(margins, axis=1)]
        np.testing.assert_allclose(wrap_angle(out[:, i] - heading[:, i]), best, atol=step_pkg)


# --------------------------------------------------------------------------- never led into a corner


@pytest.mark.parametrize("theta_deg", [30.0, 60.0, 80.0])
@pytest.mark.parametrize("turn", [1.0, -1.0])
def test_feasible_waypoint_has_a_feasible_successor(theta_deg, turn):
    """Recursive feasibility of the turn-circle rule, one step.

    A UAV at a feasible waypoint (margin >= 0) must have a feasible heading at the next
    step when the zones do not move (no-fly circles, area): it can keep turning along the
    circle that made the waypoint feasible. Configuration: heading north, the area's edge
    one turn radius to the outer side (so only the inner circle can be clear), and a no-fly
    circle tangent to the inner circle, ahead of it at angle theta from the heading.

    The discrete motion (turn by omega T, then fly v T) loiters on a regular polygon whose
    vertices lie on a circle of radius v T / (2 sin(omega T / 2)) centred at
    pos + R_c n(psi + omega T / 2), not on the continuous turn circle of radius v / omega
    centred at pos + (v / omega) n(psi) that zone_margin checks. The continuous circle sits
    about R omega T / 2 ~ 20 m ahead of the polygon's and its centre drifts ~2 m sideways
    per step, so this test fails with that rule (best successor margin about -1.7 m).
    """
    f = fleet(1)
    rt = f.turn_radius[0]
    psi = np.pi / 2
    pos = np.array([0.0, 0.0])
    e, n = unit(psi), turn * normal(psi)
    rho = 300.0
    th = np.deg2rad(theta_deg)
    u = np.cos(th) * e + np.sin(th) * n  # from the inner circle's centre towards the zone
    inner = pos + rt * n
    area = np.array([[-5000.0, -5000.0], [5000.0, 5000.0]])
    if turn > 0:  # outer side is east: edge at x = +R
        area[1, 0] = rt
    else:  # outer side is west
        area[0, 0] = -rt
    s_prev = pos - f.step_length[0] * e
    est = np.zeros((1, 2))
    none = np.zeros((1, 0, 2))

    def margin_at(center):
        cons = motion.Constraints(no_fly_centers=center[None], no_fly_radii=np.array([rho]), area=area)
        return cons, motion.waypoint_margin(s_prev[None], np.array([[psi]]), 0, none, est, f, cons)[0, 0]

    # put the zone where it makes the waypoint's margin just >= 0 (whatever circle the package uses)
    center = inner + (rt + rho) * u
    for _ in range(20):
        cons, m = margin_at(center)
        center = center - (m - 1e-7) * u
    cons, m = margin_at(center)
    assert 0.0 <= m < 1e-6
    # the outer circle is far outside the area, so the waypoint rests on the inner circle only
    outer = pos - rt * n
    assert np.min(np.minimum(outer - area[0], area[1] - outer)) - rt < -0.9 * rt
    _offsets, _grid, margins = arc_scan(pos[None], np.array([psi]), 0, none, est, f, cons)
    assert margins.max() >= -1e-6, f"no feasible successor of a feasible waypoint: best margin {margins.max():.3f} m"


def corner_problem(no_fly_center, no_fly_radius, duration=300.0):
    """The default scenario in a 6 km x 6 km box around the emitter, with one no-fly circle.

    The standoff is switched off: it is measured from the current estimate, which can jump
    by hundreds of metres in one step early on, so no rule on the waypoints can guarantee
    it; the area and the no-fly circles are static, and for them the turn-circle rule promises
    that the UAVs are never led into a corner.
    """
    d = scenario.load_scenario("default").model_dump()
    d["duration"] = duration
    d["constraints"]["standoff"] = None
    d["constraints"]["area"] = [[3000.0, 5000.0], [9000.0, 11000.0]]
    d["constraints"]["no_fly"] = [{"center": list(no_fly_center), "radius": no_fly_radius}]
    d["uav"][0]["position"] = [4000.0, 6000.0]
    d["uav"][1]["position"] = [8000.0, 6000.0]
    return problem_from_scenario(scenario.validate_scenario(d))


CORNER_CASES = [((4500.0, 9500.0), 600.0), ((7500.0, 8000.0), 500.0), ((6000.0, 6500.0), 700.0)]


def zone_violations(problem, positions):
    lo, hi = problem.world.constraints.area
    area = np.min(np.minimum(positions - lo, hi - positions), axis=-1)
    d = np.linalg.norm(positions[..., None, :] - problem.world.constraints.no_fly_centers, axis=-1)
    nofly = np.min(d - problem.world.constraints.no_fly_radii, axis=-1)
    return area.min(), nofly.min()


@pytest.mark.slow
@pytest.mark.parametrize("center,radius", CORNER_CASES)
def test_closed_loop_is_never_led_into_a_corner(center, radius):
    problem = corner_problem(center, radius)
    res = sim.simulate(problem, "gradient", "D", range(6))
    tr = res.kept_trajectories()
    area, nofly = zone_violations(problem, tr.positions)
    assert area >= -1e-6, f"left the area by {-area:.3f} m"
    assert nofly >= -1e-6, f"entered the no-fly circle by {-nofly:.3f} m"
    flagged = np.argwhere(tr.infeasible)
    assert len(flagged) == 0, f"{len(flagged)} run-steps flagged infeasible, first (run, k) = {tuple(flagged[0])}"


@pytest.mark.slow
def test_point_only_rule_would_be_led_into_a_corner(monkeypatch):
    """Counter-check: with the turn circles shrunk to points (a check of the waypoint alone)
    the same closed loop flies to the edge of the area, cannot turn away in time and leaves it."""

    def point_only(s_i, heading, i, others, estimate, fleet_, cons):
        pos = motion.advance(s_i[:, None, :], heading, np.asarray(fleet_.step_length[i]))
        zm = motion.zone_margin(pos, heading, 0.0, estimate[:, None, :], cons)
        return np.minimum(zm, motion.pair_margin(pos, others[:, None, :, :], cons))

    monkeypatch.setattr(motion, "waypoint_margin", point_only)
    problem = corner_problem(*CORNER_CASES[0])
    tr = sim.simulate(problem, "gradient", "D", range(6)).kept_trajectories()
    area, _ = zone_violations(problem, tr.positions)
    assert tr.infeasible.sum() > 100
    assert area < -50.0
