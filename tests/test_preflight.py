"""Scenarios that cannot start safely are refused before flight, naming vehicles or slots; a run
that ends in collision says so in its summary and its exit code."""

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from companion.config import load_scenario
from companion.preflight import (
    GNSS_ALT_TOLERANCE_M,
    UnsafeScenarioError,
    preflight,
    start_limits,
    start_position_report,
)
from companion.randomize import scenario_toml
from companion.sets import design_sets
from companion.team import run_team
from tests.scenarios import build
from tools import sim_cmd


def test_vehicle_inside_an_obstacle_is_refused_by_name():
    s = build(
        [[0.0, 0.0], [20.0, 0.0]],
        [[0.0, 10.0], [20.0, 10.0]],
        obstacles=[([18.0, -1.0], [22.0, 1.0])],
    )
    with pytest.raises(UnsafeScenarioError, match=r"vehicle 2 starts inside obstacle"):
        preflight(s, design_sets(s))
    with pytest.raises(UnsafeScenarioError):
        run_team(s, duration_s=1.0)


def test_slots_closer_than_the_zone_separation_are_refused_by_name():
    s = build([[0.0, 0.0], [10.0, 0.0]], [[0.0, 0.0], [3.0, 1.0]])  # 2 hw = 4.6 m
    with pytest.raises(UnsafeScenarioError, match=r"slots of vehicles 1 and 2 are 3\.00 m apart"):
        preflight(s, design_sets(s))


def test_start_speed_outside_xi_v_is_refused():
    s = build([[0.0, 0.0], [10.0, 0.0]], [[0.0, 5.0], [10.0, 5.0]], velocities=[[2.5, 0], [0, 0]])
    with pytest.raises(UnsafeScenarioError, match=r"vehicle 1 starts at 2\.50 m/s, outside Xi_v"):
        preflight(s, design_sets(s))


def test_cli_refuses_unsafe_scenario_with_exit_2(tmp_path, capsys):
    s = build([[0.0, 0.0], [10.0, 0.0]], [[0.0, 0.0], [3.0, 1.0]])
    f = tmp_path / "bad.toml"
    f.write_text(scenario_toml(s))
    rc = sim_cmd.main([str(f), "--out", str(tmp_path / "out"), "--quiet", "--no-plots"])
    assert rc == 2
    err = capsys.readouterr().err
    assert "cannot start safely" in err and "slots of vehicles 1 and 2" in err


def test_a_run_that_collides_says_so_in_summary_and_exit_code(tmp_path, capsys):
    # 1.2 m apart and closing at 2 x 1.4 m/s: inside the zones, no emergency stop can save it
    s = build(
        [[0.0, 0.0], [1.2, 0.0]],
        [[-10.0, 0.0], [10.0, 0.0]],
        velocities=[[1.4, 0.0], [-1.4, 0.0]],
        duration_s=3.0,
    )
    f = tmp_path / "crash.toml"
    f.write_text(scenario_toml(s))
    out = tmp_path / "run"
    rc = sim_cmd.main([str(f), "--out", str(out), "--quiet", "--no-plots"])
    assert rc == sim_cmd.EXIT_COLLISION
    summary = json.loads((out / "summary.json").read_text())
    assert summary["collisions"] == 1 and summary["collision_pairs"] == [[1, 2]]
    assert summary["min_separation_m"] < s.protection.collision_distance_m
    assert "COLLISION" in capsys.readouterr().err


# -- measured start positions (formation companion --check, formation launch --fleet) --------
THREE = Path(__file__).resolve().parents[1] / "configs" / "launch_three.toml"


@pytest.fixture(scope="module")
def three():
    s = load_scenario(THREE)
    return s, design_sets(s)


def test_start_limits_derive_from_the_zone_and_the_start_spacing(three):
    s, d = three
    lim = start_limits(s, d, 2)
    # launch_three: starts 9.14 m apart, collision 0.91 m -> 4.11 m; hw 2.30 m is smaller
    assert lim.max_offset_m == pytest.approx(d.zone.half_width_m)
    assert "protection-zone half-width" in lim.offset_why
    # flight height 10.06 m: half of it is above the GNSS tolerance, so 5 m holds
    assert lim.max_ground_alt_error_m == pytest.approx(GNSS_ALT_TOLERANCE_M)
    # starts 3 m apart: the pair bound (3 - 0.91) / 2 = 1.04 m is the tighter one
    close = build([[0.0, 0.0], [0.0, 3.0]], [[0.0, -5.0], [0.0, 5.0]])
    low = tuple(
        dataclasses.replace(v, position_m=np.array([*v.position_m[:2], -4.0]))
        for v in close.vehicles
    )
    close = dataclasses.replace(close, vehicles=low)
    lc = start_limits(close, design_sets(close), 1)
    dc = close.protection.collision_distance_m
    assert lc.max_offset_m == pytest.approx((3.0 - dc) / 2)
    assert lc.max_ground_alt_error_m == pytest.approx(2.0)  # half of the 4 m flight height
    # a fleet file may tighten the offset, never widen it
    assert start_limits(s, d, 2, max_offset_m=1.0).max_offset_m == 1.0
    assert start_limits(s, d, 2, max_offset_m=50.0).max_offset_m == pytest.approx(lim.max_offset_m)


def test_a_start_far_from_the_config_fails_naming_vehicle_distance_and_limit(three):
    s, d = three
    ok = start_position_report(s, d, 3, np.array([0.3, 9.144 - 0.4, 0.1]), on_ground=True)
    assert ok.ok and ok.offset_m == pytest.approx(0.5)
    far = start_position_report(s, d, 2, np.array([-6_299_610.0, 0.0, 0.0]), on_ground=True)
    assert not far.ok
    line = next(x for x in far.lines if x.startswith("FAIL"))
    assert "vehicle 2 is 6299.6 km from its configured start" in line
    assert "limit 2.30 m (the protection-zone half-width)" in line
    just = start_position_report(s, d, 2, np.array([2.4, 0.0, 0.0]), on_ground=True)
    assert not just.ok and "2.40 m from its configured start" in just.lines[0]


def test_an_underground_origin_fails_on_the_ground_only(three):
    s, d = three
    low = start_position_report(s, d, 1, np.array([0.0, -9.144, 455.66]), on_ground=True)
    assert not low.ok
    line = next(x for x in low.lines if x.startswith("FAIL"))
    assert "altitude -455.66 m (455.7 m underground)" in line and "+-5.00 m" in line
    assert start_position_report(s, d, 1, np.array([0.0, -9.144, -4.0]), on_ground=True).ok
    # armed (already flying): the ground altitude is not checked
    assert start_position_report(s, d, 1, np.array([0.0, -9.144, -10.0]), on_ground=False).ok
    nan = start_position_report(s, d, 1, np.array([np.nan, 0.0, 0.0]), on_ground=True)
    assert not nan.ok and "not finite" in nan.lines[0]
