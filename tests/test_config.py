"""Config loading: the paper preset in SI, and every bad-input case of issue 2 refused in one line.

Bad configs are written to tmp_path by editing the text of configs/paper_six_uav.toml, so each
case differs from a valid file in exactly one place.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from companion.config import DEFAULT_CONFIG, ConfigError, load_scenario

PRESET = Path(__file__).resolve().parents[1] / "configs" / "paper_six_uav.toml"
FOOT = 0.3048  # international foot [m], written here independently of companion.config.FT


def _text() -> str:
    return PRESET.read_text(encoding="utf-8")


def _write(tmp_path: Path, old: str, new: str, count: int = 1) -> Path:
    text = _text()
    assert text.count(old) >= count, f"preset no longer contains {old!r}"
    p = tmp_path / "bad.toml"
    p.write_text(text.replace(old, new, count), encoding="utf-8")
    return p


def _refused(path: Path) -> str:
    with pytest.raises(ConfigError) as info:
        load_scenario(path)
    msg = str(info.value)
    assert "\n" not in msg, "the error must be one line"
    assert str(path) in msg, "the error must name the file"
    return msg


def test_default_config_is_the_preset():
    assert DEFAULT_CONFIG.resolve() == PRESET.resolve()


def test_paper_preset_loads_in_si():
    s = load_scenario(PRESET)
    assert s.length_unit == "ft"
    assert s.model.period_s == 0.2 and s.model.dimensions == 2
    assert math.isclose(s.limits.v_emergency_m_s, 3.048, rel_tol=1e-12)  # 10 ft/s
    assert math.isclose(s.limits.a_emergency_m_s2, 3 * FOOT, rel_tol=1e-12)  # 3 ft/s^2
    assert math.isclose(s.limits.emergency_box_m, 1.524, rel_tol=1e-12)  # 5 ft
    assert math.isclose(s.limits.v_nominal_m_s, 3.048 / 1.5, rel_tol=1e-12)
    assert math.isclose(s.limits.a_nominal_m_s2, 3 * FOOT / 1.5, rel_tol=1e-12)
    assert math.isclose(s.protection.collision_distance_m, 3 * FOOT, rel_tol=1e-12)
    assert math.isclose(s.rhc.d_min_m, 60 * FOOT, rel_tol=1e-12)
    assert math.isclose(s.rhc.d_safe_m, 2 * FOOT, rel_tol=1e-12)
    assert s.rhc.max_neighbours == 2 and s.rhc.horizon == 10
    # weights are dimensionless: not converted
    assert s.emergency.q_pos == 1.0
    assert s.emergency.r > 0 and s.emergency.q_vel >= 0
    # six vehicles line abreast, 25 ft apart, flying north at 3 ft/s, at 33 ft altitude (NED)
    assert s.n_vehicles == 6 and len(s.formation.slots_m) == 6
    east = [v.position_m[1] for v in s.vehicles]
    np.testing.assert_allclose(east, np.array([-62.5, -37.5, -12.5, 12.5, 37.5, 62.5]) * FOOT)
    for v in s.vehicles:
        assert v.position_m[0] == 0.0
        assert math.isclose(v.position_m[2], -33 * FOOT, rel_tol=1e-12)
        np.testing.assert_allclose(v.velocity_m_s, [3 * FOOT, 0.0, 0.0], rtol=1e-12)
    np.testing.assert_allclose(s.formation.reference_velocity_m_s, [0.9144, 0.0, 0.0])
    np.testing.assert_allclose(s.formation.slots_m[2], [40 * FOOT, 0.0, 0.0])
    lo = s.obstacles[0].min_m
    np.testing.assert_allclose(lo[:2], [10 * FOOT, -46 * FOOT])


def test_malformed_toml(tmp_path):
    msg = _refused(_write(tmp_path, "[limits]", "[limits"))
    assert "TOML" in msg and "line" in msg


@pytest.mark.parametrize(
    "section_line, where",
    [
        ("[limits]                  # (2), (3), (8)", "limits.top_speed"),
        ("[emergency]", "emergency.top_speed"),
        ("[[vehicles]]\nid = 3", "vehicles[2].top_speed"),
    ],
)
def test_unknown_key(tmp_path, section_line, where):
    new = section_line + "\ntop_speed = 3.0"
    msg = _refused(_write(tmp_path, section_line, new))
    assert where in msg and "unknown key" in msg


def test_unknown_top_level_key(tmp_path):
    msg = _refused(_write(tmp_path, 'length_unit = "ft"', 'length_unit = "ft"\ncolour = "red"'))
    assert "colour" in msg and "unknown key" in msg


@pytest.mark.parametrize(
    "old, new, key, expected",
    [
        ("v_emergency = 10.0", 'v_emergency = "fast"', "limits.v_emergency", "a number"),
        ("horizon = 10", "horizon = 10.5", "rhc.horizon", "an integer"),
        ("line_of_sight = true", "line_of_sight = 1", "rhc.line_of_sight", "true or false"),
        ("position = [0.0, -62.5]", 'position = "west"', "vehicles[0].position", "expected"),
        ("lqr_r = ", "lqr_r = [1.0] #", "emergency.lqr_r", "a number"),
    ],
)
def test_wrong_type(tmp_path, old, new, key, expected):
    msg = _refused(_write(tmp_path, old, new))
    assert key in msg and expected in msg


@pytest.mark.parametrize(
    "old, new, key",
    [
        ("v_emergency = 10.0", "v_emergency = 0.0", "limits.v_emergency"),
        ("a_emergency = 3.0", "a_emergency = -3.0", "limits.a_emergency"),
        ("emergency_box = 5.0", "emergency_box = 0", "limits.emergency_box"),
        ("period_s = 0.2", "period_s = 0.0", "model.period_s"),
        ("collision_distance = 3.0", "collision_distance = 0.0", "protection.collision_distance"),
        ("d_min = 60.0", "d_min = -1.0", "rhc.d_min"),
        ("lqr_q_pos = 1.0", "lqr_q_pos = 0.0", "emergency.lqr_q_pos"),
    ],
)
def test_non_positive_limit(tmp_path, old, new, key):
    msg = _refused(_write(tmp_path, old, new))
    assert key in msg and "expected a number > 0" in msg


@pytest.mark.parametrize("name", ["alpha", "beta"])
@pytest.mark.parametrize("value", ["0.5", "0.999"])
def test_alpha_beta_below_one(tmp_path, name, value):
    msg = _refused(_write(tmp_path, f"{name} = 1.5", f"{name} = {value}"))
    assert f"limits.{name}" in msg and "expected a number >= 1" in msg


def test_alpha_beta_equal_one_accepted(tmp_path):
    p = _write(tmp_path, "alpha = 1.5", "alpha = 1.0")
    assert load_scenario(p).limits.alpha == 1.0


def test_vehicles_overlapping_at_start(tmp_path):
    # vehicle 2 moved to 1 ft from vehicle 1: closer than the 3 ft collision distance
    msg = _refused(_write(tmp_path, "position = [0.0, -37.5]", "position = [0.0, -61.5]"))
    assert "vehicles[1].position" in msg and "collision distance" in msg and "expected" in msg


def test_vehicles_just_outside_collision_distance_accepted(tmp_path):
    p = _write(tmp_path, "position = [0.0, -37.5]", "position = [0.0, -59.4]")
    assert load_scenario(p).n_vehicles == 6


def test_slot_count_differs_from_vehicle_count(tmp_path):
    msg = _refused(_write(tmp_path, "  [0.0, 25.0],\n", ""))
    assert "formation.slots" in msg and "one slot per vehicle (6)" in msg and "got 5" in msg


def test_missing_file(tmp_path):
    p = tmp_path / "nope.toml"
    with pytest.raises(ConfigError) as info:
        load_scenario(p)
    assert str(p) in str(info.value)


def test_neighbour_obstacle_tolerance_in_length_units(tmp_path):
    assert math.isclose(load_scenario(PRESET).rhc.neighbour_obstacle_tolerance_m, 0.01)  # default
    p = _write(tmp_path, "rho = 10.0", "rho = 10.0\nneighbour_obstacle_tolerance = 0.05")
    assert math.isclose(load_scenario(p).rhc.neighbour_obstacle_tolerance_m, 0.05 * FOOT)
    msg = _refused(_write(tmp_path, "rho = 10.0", "rho = 10.0\nneighbour_obstacle_tolerance = -1"))
    assert "rhc.neighbour_obstacle_tolerance" in msg
