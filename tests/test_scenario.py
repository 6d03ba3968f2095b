"""Tests of foxhunt.scenario: the built-in default, files, and every kind of bad input (SPEC section 6)."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest

from foxhunt.scenario import (
    Scenario,
    ScenarioError,
    load_scenario,
    parse_scenario,
    validate_scenario,
)
from foxhunt.scenario_to_problem import problem_from_scenario

# SPEC section 6's example, verbatim: "The scenario above is the built-in default".
SPEC_TOML = """\
name = "default"
duration = 300.0          # s
dt = 1.0                  # s, the sampling interval T
seed = 0
# propagation_speed = 299792458.0

[emitter]
position = [6000.0, 8000.0]   # m, truth
altitude = 0.0

[prior]
mean = [5000.0, 5000.0]
std = 3000.0              # or covariance = [[.., ..], [.., ..]]

[measurement]
sigma_toa = 1e-8          # s

[[uav]]                   # one table per UAV, in order; UAV 1 is the TDOA reference
position = [0.0, 0.0]
altitude = 1000.0
heading = 90.0            # deg, counter-clockwise from east
speed = 40.0              # m/s
max_turn_rate = 6.0       # deg/s

[[uav]]
position = [2000.0, 0.0]
altitude = 1000.0
heading = 90.0
speed = 40.0
max_turn_rate = 6.0

[constraints]
standoff = 1000.0
min_separation = 300.0
# max_separation = 20000.0
# no_fly = [{ center = [3000.0, 4000.0], radius = 800.0 }]
# area = [[-5000.0, -5000.0], [20000.0, 20000.0]]

[planner]
method = "gradient"
criterion = "D"
"""

UAV1_BLOCK = """\
[[uav]]                   # one table per UAV, in order; UAV 1 is the TDOA reference
position = [0.0, 0.0]
altitude = 1000.0
heading = 90.0            # deg, counter-clockwise from east
speed = 40.0              # m/s
max_turn_rate = 6.0       # deg/s
"""

UAV2_BLOCK = """\
[[uav]]
position = [2000.0, 0.0]
altitude = 1000.0
heading = 90.0
speed = 40.0
max_turn_rate = 6.0
"""

# Anchors that each occur exactly once in SPEC_TOML.
TOP = "seed = 0\n"  # last line before the first table: a key added after it is top-level
UAV2_SPEED = "heading = 90.0\nspeed = 40.0\n"
UAV2_POS = "position = [2000.0, 0.0]"
STD = "std = 3000.0"
CONS = "min_separation = 300.0\n"


def edited(*edits: tuple[str, str]) -> str:
    """SPEC_TOML with each (old, new) replacement applied; every `old` must occur exactly once."""
    text = SPEC_TOML
    for old, new in edits:
        assert text.count(old) == 1, f"test bug: {old!r} occurs {text.count(old)} times"
        text = text.replace(old, new)
    return text


def write(tmp_path: Path, text: str | bytes, name: str = "scenario.toml") -> Path:
    path = tmp_path / name
    if isinstance(text, bytes):
        path.write_bytes(text)
    else:
        path.write_text(text, encoding="utf-8")
    return path


def one_line(msg: str) -> None:
    assert msg, "empty error message"
    assert "\n" not in msg and "\r" not in msg, f"not one line: {msg!r}"
    assert "Traceback" not in msg


def names_key(msg: str, key: str) -> bool:
    """`key` (a dotted path such as "uav[2].speed") occurs in `msg` as a whole key path."""
    return re.search(rf"(?<![\w.\]]){re.escape(key)}(?![\w])", msg) is not None


def load_error(path: Path) -> str:
    with pytest.raises(ScenarioError) as ei:
        load_scenario(path)
    msg = str(ei.value)
    one_line(msg)
    return msg


# --------------------------------------------------------------------------- the built-in default


def test_default_loads_by_name_and_has_spec_values():
    sc = load_scenario("default")
    assert isinstance(sc, Scenario)
    assert sc.name == "default"
    assert sc.duration == 300.0
    assert sc.dt == 1.0
    assert sc.steps == 300
    assert sc.seed == 0
    assert sc.propagation_speed == 299792458.0
    assert sc.emitter.position == [6000.0, 8000.0]
    assert sc.emitter.altitude == 0.0
    assert sc.prior.mean == [5000.0, 5000.0]
    assert sc.prior.std == 3000.0
    assert sc.prior.covariance is None
    np.testing.assert_array_equal(sc.prior.matrix(), [[9.0e6, 0.0], [0.0, 9.0e6]])
    assert sc.measurement.sigma_toa == 1e-8
    assert len(sc.uav) == 2
    expected_uavs = [([0.0, 0.0], 1000.0, 90.0, 40.0, 6.0), ([2000.0, 0.0], 1000.0, 90.0, 40.0, 6.0)]
    for uav, (pos, alt, heading, speed, turn) in zip(sc.uav, expected_uavs):
        assert uav.position == pos
        assert uav.altitude == alt
        assert uav.heading == heading
        assert uav.speed == speed
        assert uav.max_turn_rate == turn
    assert sc.constraints.standoff == 1000.0
    assert sc.constraints.min_separation == 300.0
    assert sc.constraints.max_separation is None
    assert list(sc.constraints.no_fly) == []
    assert sc.constraints.area is None
    assert sc.planner.method == "gradient"
    assert sc.planner.criterion == "D"


def test_default_equals_the_spec_example_text():
    assert load_scenario("default") == parse_scenario(SPEC_TOML, "spec")
    assert load_scenario("default").to_dict() == parse_scenario(SPEC_TOML, "spec").to_dict()


def test_a_file_path_works_as_str_and_path(tmp_path):
    path = write(tmp_path, edited(("duration = 300.0", "duration = 20.0"), ('name = "default"', 'name = "short"')))
    for source in (path, str(path)):
        sc = load_scenario(source)
        assert sc.name == "short"
        assert sc.duration == 20.0
        assert sc.steps == 20
        assert sc.emitter.position == [6000.0, 8000.0]


def test_file_with_optional_sections_and_covariance(tmp_path):
    path = write(
        tmp_path,
        edited(
            (STD, "covariance = [[4.0e6, 1.0e6], [1.0e6, 9.0e6]]"),
            ("# max_separation = 20000.0", "max_separation = 20000.0"),
            (
                "# no_fly = [{ center = [3000.0, 4000.0], radius = 800.0 }]",
                "no_fly = [{ center = [3000.0, 4000.0], radius = 800.0 }]",
            ),
            ("# area = [[-5000.0, -5000.0], [20000.0, 20000.0]]", "area = [[-5000.0, -5000.0], [20000.0, 20000.0]]"),
        ),
    )
    sc = load_scenario(path)
    np.testing.assert_array_equal(sc.prior.matrix(), [[4.0e6, 1.0e6], [1.0e6, 9.0e6]])
    assert sc.prior.std is None
    assert sc.constraints.max_separation == 20000.0
    assert len(sc.constraints.no_fly) == 1
    assert sc.constraints.no_fly[0].center == [3000.0, 4000.0]
    assert sc.constraints.no_fly[0].radius == 800.0
    assert sc.constraints.area == [[-5000.0, -5000.0], [20000.0, 20000.0]]


def test_three_uavs_are_accepted(tmp_path):
    third = UAV2_BLOCK.replace("[2000.0, 0.0]", "[4000.0, 0.0]")
    sc = load_scenario(write(tmp_path, edited((UAV2_BLOCK, UAV2_BLOCK + "\n" + third))))
    assert [u.position for u in sc.uav] == [[0.0, 0.0], [2000.0, 0.0], [4000.0, 0.0]]


# --------------------------------------------------------------------------- bad input names the key

BAD = [
    # unknown keys
    ("unknown-top-level-key", [(TOP, TOP + "colour = 1.0\n")], "colour"),
    ("unknown-key-in-emitter", [("altitude = 0.0\n", "altitude = 0.0\ncolour = 1.0\n")], "emitter.colour"),
    ("unknown-key-in-uav2", [(UAV2_SPEED, UAV2_SPEED + "colour = 1.0\n")], "uav[2].colour"),
    ("unknown-key-in-planner", [('criterion = "D"\n', 'criterion = "D"\nlookahead = 3\n')], "planner.lookahead"),
    ("unknown-table", [(TOP, TOP + "\n[wind]\nspeed = 3.0\n")], "wind"),
    # wrong types
    ("string-for-dt", [("dt = 1.0", 'dt = "1.0"')], "dt"),
    ("string-for-uav2-speed", [(UAV2_SPEED, 'heading = 90.0\nspeed = "fast"\n')], "uav[2].speed"),
    ("bool-for-sigma_toa", [("sigma_toa = 1e-8", "sigma_toa = true")], "measurement.sigma_toa"),
    ("bool-for-emitter-altitude", [("altitude = 0.0\n", "altitude = false\n")], "emitter.altitude"),
    ("string-for-std", [(STD, 'std = "3 km"')], "prior.std"),
    ("string-in-covariance", [(STD, 'covariance = [[1.0, "a"], [0.0, 1.0]]')], "prior.covariance"),
    ("float-for-seed", [("seed = 0", "seed = 1.5")], "seed"),
    ("negative-seed", [("seed = 0", "seed = -1")], "seed"),
    ("number-for-name", [('name = "default"', "name = 5")], "name"),
    # NaN and inf
    ("nan-dt", [("dt = 1.0", "dt = nan")], "dt"),
    ("inf-duration", [("duration = 300.0", "duration = inf")], "duration"),
    ("nan-in-emitter-position", [("position = [6000.0, 8000.0]", "position = [nan, 8000.0]")], "emitter.position"),
    ("inf-sigma_toa", [("sigma_toa = 1e-8", "sigma_toa = inf")], "measurement.sigma_toa"),
    ("minus-inf-uav2-speed", [(UAV2_SPEED, "heading = 90.0\nspeed = -inf\n")], "uav[2].speed"),
    ("nan-prior-mean", [("mean = [5000.0, 5000.0]", "mean = [5000.0, nan]")], "prior.mean"),
    ("inf-max_separation", [("# max_separation = 20000.0", "max_separation = inf")], "constraints.max_separation"),
    ("nan-standoff", [("standoff = 1000.0", "standoff = nan")], "constraints.standoff"),
    # non-positive / negative values
    ("zero-uav2-speed", [(UAV2_SPEED, "heading = 90.0\nspeed = 0.0\n")], "uav[2].speed"),
    ("negative-uav2-speed", [(UAV2_SPEED, "heading = 90.0\nspeed = -40.0\n")], "uav[2].speed"),
    ("zero-uav1-speed", [("speed = 40.0              # m/s", "speed = 0.0")], "uav[1].speed"),
    ("zero-dt", [("dt = 1.0", "dt = 0.0")], "dt"),
    ("negative-dt", [("dt = 1.0", "dt = -1.0")], "dt"),
    ("zero-sigma_toa", [("sigma_toa = 1e-8", "sigma_toa = 0.0")], "measurement.sigma_toa"),
    ("negative-sigma_toa", [("sigma_toa = 1e-8", "sigma_toa = -1e-8")], "measurement.sigma_toa"),
    ("negative-standoff", [("standoff = 1000.0", "standoff = -1.0")], "constraints.standoff"),
    ("zero-std", [(STD, "std = 0.0")], "prior.std"),
    ("zero-turn-rate", [("max_turn_rate = 6.0       # deg/s", "max_turn_rate = 0.0")], "uav[1].max_turn_rate"),
    ("zero-propagation-speed", [(TOP, TOP + "propagation_speed = 0.0\n")], "propagation_speed"),
    ("negative-process-noise", [(TOP, TOP + "\n[estimator]\nprocess_noise = -1.0\n")], "estimator.process_noise"),
    (
        "zero-no-fly-radius",
        [(CONS, CONS + "no_fly = [{ center = [0.0, 0.0], radius = 0.0 }]\n")],
        "constraints.no_fly[1].radius",
    ),
    # outside the physically sensible ranges (each of these crashed a run mid-way)
    ("tiny-propagation-speed", [(TOP, TOP + "propagation_speed = 1e-300\n")], "propagation_speed"),
    ("huge-propagation-speed", [(TOP, TOP + "propagation_speed = 1e300\n")], "propagation_speed"),
    ("tiny-sigma_toa", [("sigma_toa = 1e-8", "sigma_toa = 1e-100")], "measurement.sigma_toa"),
    ("sigma_toa-1e-14", [("sigma_toa = 1e-8", "sigma_toa = 1e-14")], "measurement.sigma_toa"),
    ("tiny-std", [(STD, "std = 1e-100")], "prior.std"),
    ("huge-std", [(STD, "std = 1e160")], "prior.std"),
    ("std-1e150", [(STD, "std = 1e150")], "prior.std"),
    ("huge-covariance", [(STD, "covariance = [[1e300, 0.0], [0.0, 1e300]]")], "prior.covariance"),
    ("huge-uav2-position", [(UAV2_POS, "position = [1e200, 0.0]")], "uav[2].position"),
    ("huge-emitter-position", [("position = [6000.0, 8000.0]", "position = [6000.0, 1e200]")], "emitter.position"),
    (
        "huge-uav2-altitude",
        [(UAV2_BLOCK, UAV2_BLOCK.replace("altitude = 1000.0", "altitude = 1e200"))],
        "uav[2].altitude",
    ),
    ("prior-too-wide-for-the-noise", [("sigma_toa = 1e-8", "sigma_toa = 1e-12"), (STD, "std = 30000.0")], "prior"),
    ("range-noise-too-small", [(TOP, TOP + "propagation_speed = 343.0\n")], "measurement.sigma_toa"),
    ("huge-emitter-altitude", [("altitude = 0.0\n", "altitude = 1e200\n")], "emitter.altitude"),
    ("huge-uav2-speed", [(UAV2_SPEED, "heading = 90.0\nspeed = 1e300\n")], "uav[2].speed"),
    ("tiny-turn-rate", [("max_turn_rate = 6.0       # deg/s", "max_turn_rate = 1e-300")], "uav[1].max_turn_rate"),
    (
        "huge-outlier-delay",
        [("sigma_toa = 1e-8", "sigma_toa = 1e-8\noutlier_delay = 1e300")],
        "measurement.outlier_delay",
    ),
    ("huge-standoff", [("standoff = 1000.0", "standoff = 1e300")], "constraints.standoff"),
    ("huge-process-noise", [(TOP, TOP + "\n[estimator]\nprocess_noise = 1e300\n")], "estimator.process_noise"),
    # UAV count
    ("one-uav", [(UAV2_BLOCK, "")], "uav"),
    ("no-uav", [(UAV1_BLOCK, ""), (UAV2_BLOCK, "")], "uav"),
    # positions that are not two numbers
    ("uav2-position-3-numbers", [(UAV2_POS, "position = [2000.0, 0.0, 5.0]")], "uav[2].position"),
    ("uav2-position-1-number", [(UAV2_POS, "position = [2000.0]")], "uav[2].position"),
    ("uav2-position-string", [(UAV2_POS, 'position = "2000, 0"')], "uav[2].position"),
    ("uav2-position-number", [(UAV2_POS, "position = 2000.0")], "uav[2].position"),
    (
        "emitter-position-3-numbers",
        [("position = [6000.0, 8000.0]", "position = [6000.0, 8000.0, 0.0]")],
        "emitter.position",
    ),
    ("prior-mean-1-number", [("mean = [5000.0, 5000.0]", "mean = [5000.0]")], "prior.mean"),
    ("emitter-position-missing", [("position = [6000.0, 8000.0]   # m, truth\n", "")], "emitter.position"),
    # planner
    ("unknown-planner", [('method = "gradient"', 'method = "teleport"')], "planner.method"),
    ("unknown-criterion", [('criterion = "D"', 'criterion = "Q"')], "planner.criterion"),
    ("lower-case-criterion", [('criterion = "D"', 'criterion = "d"')], "planner.criterion"),
    ("unknown-estimator", [(TOP, TOP + '\n[estimator]\nmethod = "magic"\n')], "estimator.method"),
    # planner tuning keys (search: grid, sweeps; horizon: horizon, iterations)
    ("even-grid", [('criterion = "D"\n', 'criterion = "D"\ngrid = 8\n')], "planner.grid"),
    ("grid-below-3", [('criterion = "D"\n', 'criterion = "D"\ngrid = 1\n')], "planner.grid"),
    ("float-grid", [('criterion = "D"\n', 'criterion = "D"\ngrid = 9.0\n')], "planner.grid"),
    ("string-grid", [('criterion = "D"\n', 'criterion = "D"\ngrid = "fine"\n')], "planner.grid"),
    ("zero-sweeps", [('criterion = "D"\n', 'criterion = "D"\nsweeps = 0\n')], "planner.sweeps"),
    ("zero-horizon", [('criterion = "D"\n', 'criterion = "D"\nhorizon = 0\n')], "planner.horizon"),
    ("float-horizon", [('criterion = "D"\n', 'criterion = "D"\nhorizon = 2.5\n')], "planner.horizon"),
    ("negative-iterations", [('criterion = "D"\n', 'criterion = "D"\niterations = -3\n')], "planner.iterations"),
    ("bool-iterations", [('criterion = "D"\n', 'criterion = "D"\niterations = true\n')], "planner.iterations"),
    ("huge-horizon", [('criterion = "D"\n', 'criterion = "D"\nhorizon = 100000\n')], "planner.horizon"),
    # prior covariance
    ("covariance-not-symmetric", [(STD, "covariance = [[4.0e6, 1.0e6], [0.5e6, 9.0e6]]")], "prior.covariance"),
    ("covariance-indefinite", [(STD, "covariance = [[1.0e6, 2.0e6], [2.0e6, 1.0e6]]")], "prior.covariance"),
    ("covariance-negative-definite", [(STD, "covariance = [[-1.0e6, 0.0], [0.0, -1.0e6]]")], "prior.covariance"),
    ("covariance-singular", [(STD, "covariance = [[1.0e6, 1.0e6], [1.0e6, 1.0e6]]")], "prior.covariance"),
    ("covariance-3x3", [(STD, "covariance = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]")], "prior.covariance"),
    ("covariance-row-of-3", [(STD, "covariance = [[1.0, 0.0, 0.0], [0.0, 1.0]]")], "prior.covariance"),
    ("both-std-and-covariance", [(STD, STD + "\ncovariance = [[1.0, 0.0], [0.0, 1.0]]")], "prior"),
    ("neither-std-nor-covariance", [(STD, "")], "prior"),
    # duration and dt
    ("duration-not-multiple-of-dt", [("duration = 300.0", "duration = 300.5")], "duration"),
    ("dt-does-not-divide-duration", [("dt = 1.0", "dt = 0.7")], "duration"),
    ("duration-shorter-than-dt", [("duration = 300.0", "duration = 0.5")], "duration"),
    # separations and area
    (
        "max-equals-min-separation",
        [("# max_separation = 20000.0", "max_separation = 300.0")],
        "constraints.max_separation",
    ),
    (
        "max-below-min-separation",
        [("# max_separation = 20000.0", "max_separation = 200.0")],
        "constraints.max_separation",
    ),
    (
        "area-xmin-above-xmax",
        [("# area = [[-5000.0, -5000.0], [20000.0, 20000.0]]", "area = [[20000.0, -5000.0], [-5000.0, 20000.0]]")],
        "constraints.area",
    ),
    (
        "area-empty-in-y",
        [("# area = [[-5000.0, -5000.0], [20000.0, 20000.0]]", "area = [[-5000.0, 7.0], [20000.0, 7.0]]")],
        "constraints.area",
    ),
    (
        "area-corner-of-3",
        [("# area = [[-5000.0, -5000.0], [20000.0, 20000.0]]", "area = [[-5000.0, -5000.0, 0.0], [20000.0, 20000.0]]")],
        "constraints.area",
    ),
    (
        "area-one-corner",
        [("# area = [[-5000.0, -5000.0], [20000.0, 20000.0]]", "area = [[-5000.0, -5000.0]]")],
        "constraints.area",
    ),
    (
        "area-flat-list",
        [("# area = [[-5000.0, -5000.0], [20000.0, 20000.0]]", "area = [-5000.0, -5000.0, 20000.0, 20000.0]")],
        "constraints.area",
    ),
]


@pytest.mark.parametrize("edits, key", [pytest.param(e, k, id=i) for i, e, k in BAD])
def test_bad_input_raises_one_line_naming_file_and_key(tmp_path, edits, key):
    path = write(tmp_path, edited(*edits))
    msg = load_error(path)
    assert str(path) in msg, msg
    rest = msg.replace(str(path), "")
    assert names_key(rest, key), f"{key!r} not named in {msg!r}"


def test_both_or_neither_std_and_covariance_mention_both(tmp_path):
    for edits in ([(STD, STD + "\ncovariance = [[1.0, 0.0], [0.0, 1.0]]")], [(STD, "")]):
        msg = load_error(write(tmp_path, edited(*edits)))
        assert "std" in msg and "covariance" in msg, msg


def test_parse_scenario_names_its_origin():
    with pytest.raises(ScenarioError) as ei:
        parse_scenario(edited(("dt = 1.0", "dt = 0.0")), "my-origin")
    one_line(str(ei.value))
    assert "my-origin" in str(ei.value)
    assert names_key(str(ei.value).replace("my-origin", ""), "dt")


def test_unknown_key_with_brackets_in_its_name_is_named(tmp_path):
    # A quoted TOML key may contain brackets; the message must still name it.
    path = write(tmp_path, edited(("speed = 40.0              # m/s", 'speed = 40.0\n"speed[m/s]" = 40.0')))
    msg = load_error(path)
    assert "speed[m/s]" in msg, msg


def test_unknown_key_with_a_newline_in_its_name_stays_one_line(tmp_path):
    msg = load_error(write(tmp_path, edited((TOP, TOP + '"col\\nour" = 1.0\n'))))
    assert "col" in msg and "our" in msg


def test_huge_step_count_is_a_scenario_error(tmp_path):
    # duration / dt overflows to inf: bad input, so a ScenarioError naming duration, not OverflowError.
    path = write(tmp_path, edited(("duration = 300.0", "duration = 1e300"), ("dt = 1.0", "dt = 1e-300")))
    msg = load_error(path)
    assert names_key(msg.replace(str(path), ""), "duration") or names_key(msg.replace(str(path), ""), "dt"), msg


# --------------------------------------------------------------------------- syntax errors and files


def _line_of(text: str, fragment: str) -> int:
    return next(i for i, line in enumerate(text.splitlines(), start=1) if fragment in line)


@pytest.mark.parametrize(
    "old, new, bad_line",
    [
        pytest.param("dt = 1.0", "dt = = 1.0", "dt = = 1.0", id="double-equals"),
        pytest.param("sigma_toa = 1e-8", "sigma_toa = 1e-8 s", "sigma_toa = 1e-8 s", id="trailing-garbage"),
        pytest.param('method = "gradient"', 'method = "gradient', 'method = "gradient', id="unterminated-string"),
        pytest.param("standoff = 1000.0", "standoff = 1000.0\nstandoff = 2.0", "standoff = 2.0", id="duplicate-key"),
    ],
)
def test_toml_syntax_error_names_file_and_line(tmp_path, old, new, bad_line):
    text = edited((old, new))
    line = _line_of(text, bad_line)
    path = write(tmp_path, text)
    msg = load_error(path)
    assert str(path) in msg
    assert re.search(rf"\bline {line}\b", msg), f"line {line} not in {msg!r}"


def test_missing_file(tmp_path):
    path = tmp_path / "nope.toml"
    msg = load_error(path)
    assert str(path) in msg


def test_directory_is_not_a_scenario(tmp_path):
    (tmp_path / "scenario.d").mkdir()
    path = tmp_path / "scenario.d"
    msg = load_error(path)
    assert str(path) in msg


def test_file_that_is_not_utf8(tmp_path):
    path = write(tmp_path, b'name = "\xff\xfe"\n')
    msg = load_error(path)
    assert str(path) in msg


def test_empty_file_names_a_missing_required_key(tmp_path):
    path = write(tmp_path, "")
    msg = load_error(path).replace(str(path), "")
    required = ("duration", "dt", "emitter", "prior", "measurement", "uav")
    assert any(names_key(msg, k) for k in required), msg


# --------------------------------------------------------------------------- with_overrides and to_dict


def test_with_overrides_replaces_keys_and_leaves_the_original():
    sc = load_scenario("default")
    new = sc.with_overrides(planner={"method": "orbit"}, seed=7)
    assert new.planner.method == "orbit"
    assert new.planner.criterion == "D"  # the rest of the section is kept
    assert new.seed == 7
    assert new.emitter == sc.emitter
    assert sc.planner.method == "gradient" and sc.seed == 0


@pytest.mark.parametrize(
    "overrides, key",
    [
        pytest.param({"planner": {"method": "teleport"}}, "planner.method", id="unknown-planner"),
        pytest.param({"planner": {"criterion": "Z"}}, "planner.criterion", id="unknown-criterion"),
        pytest.param({"seed": -1}, "seed", id="negative-seed"),
        pytest.param({"duration": 300.5}, "duration", id="duration-not-multiple"),
        pytest.param({"constraints": {"max_separation": 100.0}}, "constraints.max_separation", id="max-sep"),
        pytest.param({"measurement": {"sigma_toa": float("nan")}}, "measurement.sigma_toa", id="nan"),
    ],
)
def test_with_overrides_validates_again(overrides, key):
    with pytest.raises(ScenarioError) as ei:
        load_scenario("default").with_overrides(**overrides)
    one_line(str(ei.value))
    assert names_key(str(ei.value), key), str(ei.value)


def test_with_overrides_of_an_unknown_section_is_a_scenario_error():
    with pytest.raises(ScenarioError) as ei:
        load_scenario("default").with_overrides(wind={"speed": 3.0})
    one_line(str(ei.value))
    assert "wind" in str(ei.value)


MINIMAL = """\
duration = 10.0
dt = 0.5

[emitter]
position = [100.0, 200.0]

[prior]
mean = [0.0, 0.0]
std = 500.0

[measurement]
sigma_toa = 2e-9

[[uav]]
position = [0.0, 0.0]

[[uav]]
position = [50.0, 0.0]
"""


def test_to_dict_has_defaults_filled_in(tmp_path):
    sc = load_scenario(write(tmp_path, MINIMAL))
    d = sc.to_dict()
    assert d["duration"] == 10.0 and d["dt"] == 0.5
    assert d["propagation_speed"] == 299792458.0
    assert d["emitter"]["position"] == [100.0, 200.0]
    assert d["emitter"]["altitude"] == 0.0
    assert d["estimator"]["process_noise"] == 0.0
    assert d["planner"]["method"] == "gradient"
    assert "criterion" in d["planner"]
    assert "seed" in d and "name" in d
    for uav in d["uav"]:
        assert {"position", "altitude", "heading", "speed", "max_turn_rate"} <= set(uav)
    assert {"standoff", "min_separation", "max_separation", "no_fly", "area"} <= set(d["constraints"])
    # JSON-ready and a faithful description: it validates back to the same scenario.
    assert json.loads(json.dumps(d, allow_nan=False)) == d
    assert validate_scenario(d) == sc


def test_planner_tuning_keys_reach_the_planner_options():
    from foxhunt.planning.planners import PlannerOptions

    sc = load_scenario("default")
    assert problem_from_scenario(sc).planner_options == PlannerOptions()  # the defaults
    sc = sc.with_overrides(planner={"method": "horizon", "grid": 21, "sweeps": 2, "horizon": 4, "iterations": 5})
    assert problem_from_scenario(sc).planner_options == PlannerOptions(grid=21, sweeps=2, horizon=4, iterations=5)
    with pytest.raises(ScenarioError, match=r"planner\.grid: must be odd"):
        sc.with_overrides(planner={"grid": 20})


@pytest.mark.parametrize(
    "over",
    [
        {"measurement": {"sigma_toa": 1e-11}, "prior": {"std": 2000.0}},  # prior std / range noise 6.7e5
        {"measurement": {"sigma_toa": 1e-3}},
        {"prior": {"std": 1e-2}},
        {"prior": {"std": 1e7}, "measurement": {"sigma_toa": 1e-4}},
        {"propagation_speed": 343.0, "measurement": {"sigma_toa": 1e-5}, "prior": {"std": 300.0}},  # sound
        {"uav": "max_turn_rate", "value": 1e-3},
        {"uav": "speed", "value": 1e3},
        {"measurement": {"sigma_toa": 1e-8, "outlier_delay": 1.0, "outlier_fraction": 0.1}},
    ],
)
def test_the_edges_of_the_sensible_ranges_run_without_warnings(over):
    """The bounds are inclusive and a short run at each of them, with every estimator, completes with
    finite results (pytest turns any RuntimeWarning into an error here)."""
    import numpy as np

    from foxhunt.sim import simulate

    sc = load_scenario("default")
    if "uav" in over:
        over = {"uav": [{**u.model_dump(), over["uav"]: over["value"]} for u in sc.uav]}
    for method in ("ekf", "iekf", "ukf", "pf"):
        case = sc.with_overrides(duration=30.0, estimator={"method": method, "particles": 300}, **over)
        tr = simulate(problem_from_scenario(case), "gradient", "D", [0, 1]).kept_trajectories()
        assert np.all(np.isfinite(tr.est)) and np.all(np.isfinite(tr.cov)) and np.all(np.isfinite(tr.positions))


# --------------------------------------------------------------------------- sizes


def test_a_huge_or_multiline_name_is_refused_and_a_long_one_taken(tmp_path):
    # A 50 MB name once took 8 GB and minutes in drawing the plot title.
    for name, why in (
        ("x" * 1_000_000, "must be at most 200 characters, got 1000000"),
        ("two\\nlines", "must not contain control characters or line breaks"),
        ("tab\\there", "must not contain control characters or line breaks"),
    ):
        msg = load_error(write(tmp_path, edited(('name = "default"', f'name = "{name}"'))))
        assert names_key(msg.replace(str(tmp_path), ""), "name") and why in msg and len(msg) < 250, msg[:300]
    assert parse_scenario(edited(('name = "default"', f'name = "{"é" * 200}"'))).name == "é" * 200


@pytest.mark.parametrize(
    "edits, key",
    [
        pytest.param(
            [("sigma_toa = 1e-8", f'sigma_toa = "{"z" * 1_000_000}"')], "measurement.sigma_toa", id="bad-value"
        ),
        pytest.param([('method = "gradient"', f'method = "{"g" * 1_000_000}"')], "planner.method", id="planner"),
        pytest.param([(TOP, TOP + f'"{"k" * 1_000_000}" = 1.0\n')], "k" * 80, id="unknown-key"),
        pytest.param([(UAV2_POS, f"position = [{', '.join(['1.0'] * 200_000)}]")], "uav[2].position", id="long-list"),
    ],
)
def test_an_error_quotes_a_huge_value_or_key_cut_short(tmp_path, edits, key):
    msg = load_error(write(tmp_path, edited(*edits)))
    assert len(msg) < 300 and key in msg, msg[:400]


def test_the_uav_and_no_fly_lists_are_bounded(tmp_path):
    uavs = UAV2_BLOCK * 100  # 101 UAVs
    msg = load_error(write(tmp_path, edited((UAV2_BLOCK, uavs))))
    assert "uav: at most 100 [[uav]] tables, got 101" in msg, msg
    circles = ", ".join(["{ center = [3000.0, 4000.0], radius = 800.0 }"] * 1001)
    msg = load_error(
        write(tmp_path, edited(("# no_fly = [{ center = [3000.0, 4000.0], radius = 800.0 }]", f"no_fly = [{circles}]")))
    )
    assert "constraints.no_fly: must have at most 1000 items, got 1001" in msg, msg
    assert len(parse_scenario(edited((UAV2_BLOCK, UAV2_BLOCK * 99))).uav) == 100


def test_a_scenario_file_over_10_mib_is_refused_unread(tmp_path):
    path = write(tmp_path, SPEC_TOML + "#" * (10 * 2**20))
    msg = load_error(path)
    assert msg == f"{path}: larger than 10 MiB: not a scenario file"
    assert load_scenario(write(tmp_path, SPEC_TOML + "#" * (10 * 2**20 - len(SPEC_TOML) - 1))).name == "default"
