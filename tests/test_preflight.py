"""Scenarios that cannot start safely are refused before flight, naming vehicles or slots; a run
that ends in collision says so in its summary and its exit code."""

import json

import pytest

from companion.preflight import UnsafeScenarioError, preflight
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
